"""`epg merge A.epg B.epg -o OUT.epg [--align]`: one map from two built with the same encoders
(`--align`: B moved into A's frame by `epg align B --to A` first)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.align_cmd import add_unverified, report
from epg.cli.args import add_output, float_list
from epg.errors import EpgError
from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output
from epg.mapping.merge import merge_maps
from epg.mapping.sampler import POLICIES
from epg.tasks.align import align_sessions
from epg.tasks.fleet import finish_merged


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("merge", help="merge two maps", description=__doc__)
    p.add_argument("first", type=Path, metavar="A.epg")
    p.add_argument("second", type=Path, metavar="B.epg")
    add_output(p, "OUT.epg")
    p.add_argument("--offset", type=float_list(3), default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="world offset applied to B")
    p.add_argument("--align", action="store_true",
                   help="find the transform that puts B in A's frame first (epg align B --to A); "
                        "refuses when they do not overlap")
    p.add_argument("--scale", action="store_true", help="with --align: also estimate a scale")
    add_unverified(p)
    p.add_argument("--policy", choices=POLICIES, default="latest",
                   help="on a shared cell keep B's node (latest) or the better-centred one")
    return p


def run(args: argparse.Namespace) -> int:
    check_output(args.output, [args.first, args.second], what="map")
    first, second = load_map(args.first, verify=True), load_map(args.second, verify=True)
    alignment = None
    if args.align:
        alignment = align_sessions(second, first, scale=args.scale, progress=sys.stderr.isatty()
                                   ).require_overlap(args.unverified)
        for line in report(alignment):
            print(line, file=sys.stderr)
    elif args.scale or args.unverified:
        raise EpgError(f"{'--scale' if args.scale else '--unverified'} goes with --align")
    merged = merge_maps(first, second, args.offset, args.policy,
                        None if alignment is None else alignment.transform,
                        None if alignment is None else alignment.to_json())
    info = merged.build["merged"]
    finish_merged(merged, lambda message: print(message, file=sys.stderr))
    save_map(merged, args.output)
    print(f"wrote {args.output}: {len(merged)} nodes ({info['nodes_a']} + {info['nodes_b']} "
          f"before shared cells were resolved by '{args.policy}')", file=sys.stderr)
    return 0
