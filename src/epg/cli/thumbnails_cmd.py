"""`epg thumbnails MAP [--px PX]`: store JPEG thumbnails of every node in the map, read from its
sources (run it where the data is), so the map shows its nodes wherever it is copied; `--px 0`
removes them. The whole map is verified first: a damaged map is refused, not rewritten."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import count
from epg.graph.storage import load_map, save_map
from epg.graph.views import THUMBNAIL_BYTES, THUMBNAIL_END, THUMBNAIL_PX, NodeViews, attach_thumbnails
from epg.io.atomic import check_output


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("thumbnails", help="store node thumbnails in a map", description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    p.add_argument("--px", type=count(0, 1024), default=THUMBNAIL_PX,
                   help=f"longest side of a thumbnail, pixels ({THUMBNAIL_PX}); 0 removes them")
    p.add_argument("--data-root", type=Path, default=None,
                   help="where the map's dataset lies now, if it moved")
    return p


def run(args: argparse.Namespace) -> int:
    check_output(args.map, what="map")
    graph = load_map(args.map, mmap=False, verify=True)
    for key in (THUMBNAIL_BYTES, THUMBNAIL_END):
        graph.extras.pop(key, None)
    if args.px:
        with NodeViews(graph, args.data_root) as views:
            stored = attach_thumbnails(graph, args.px, views.source_image)
        print(f"thumbnails: {len(graph)} nodes at {args.px} px, {stored / 1e6:.2f} MB "
              f"({stored / max(len(graph), 1) / 1e3:.1f} kB a node)", file=sys.stderr)
    save_map(graph, args.map)
    print(f"wrote {args.map}", file=sys.stderr)
    return 0
