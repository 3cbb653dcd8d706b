"""`epg merge A.epg B.epg -o OUT.epg`: one map from two built with the same encoders."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import float_list, output_path
from epg.graph.storage import load_map, save_map
from epg.mapping.merge import merge_maps
from epg.mapping.sampler import POLICIES


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("merge", help="merge two maps", description=__doc__)
    p.add_argument("first", type=Path, metavar="A.epg")
    p.add_argument("second", type=Path, metavar="B.epg")
    p.add_argument("-o", "--output", required=True, type=output_path, metavar="OUT.epg")
    p.add_argument("--offset", type=float_list(3), default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="world offset applied to B")
    p.add_argument("--policy", choices=POLICIES, default="latest",
                   help="on a shared cell keep B's node (latest) or the better-centred one")
    return p


def run(args: argparse.Namespace) -> int:
    merged = merge_maps(load_map(args.first), load_map(args.second), args.offset, args.policy)
    save_map(merged, args.output)
    info = merged.build["merged"]
    print(f"wrote {args.output}: {len(merged)} nodes ({info['nodes_a']} + {info['nodes_b']} "
          f"before shared cells were resolved by '{args.policy}')", file=sys.stderr)
    return 0
