"""`epg compact DIR/NAME.epg`: fold a live map's journal (DIR/NAME.journal) into the map file,
atomically, with its node images in DIR/NAME.frames/ and the re-localization profile and
verdict `epg build` stores; a no-op when there is no journal. A map open in a running
`epg serve --live-dir` is refused (the server compacts it when it stops)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("compact", help="fold a live map's journal into its map file", description=__doc__)
    p.add_argument("map", type=Path, metavar="DIR/NAME.epg")
    return p


def run(args: argparse.Namespace) -> int:
    from epg.tasks.live import compact_live_map

    folded = compact_live_map(args.map, log=lambda m: print(m, file=sys.stderr))
    if not folded:
        print(f"{args.map}: no journal; nothing to compact", file=sys.stderr)
    return 0
