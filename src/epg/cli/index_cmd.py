"""`epg index MAP --kind ivf`: build the search indexes and the contracted route graph once and
store them in the map (the whole map is verified first: a damaged map is refused, not
rewritten with fresh checksums)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output
from epg.tasks.index import store_indexes


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("index", help="store search indexes and the route graph in a map", description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    p.add_argument("--kind", choices=["auto", "exact", "ivf", "fastscan", "none"], default="auto",
                   help="index to store; 'none' removes stored indexes and the route graph "
                        "(auto: fastscan above 50 k nodes)")
    return p


def run(args: argparse.Namespace) -> int:
    check_output(args.map, what="map")
    graph = load_map(args.map, mmap=False, verify=True)
    for stored in store_indexes(graph, args.kind):
        print(stored.describe(), file=sys.stderr)
    save_map(graph, args.map)
    print(f"wrote {args.map}", file=sys.stderr)
    return 0
