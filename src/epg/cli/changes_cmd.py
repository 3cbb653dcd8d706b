"""`epg changes MAP --since STAMP [--json]`: the nodes whose view a later session replaced
(the place changed), or that it added, at or after STAMP (`epg update` records them)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from epg.cli.args import add_json, existing_path, finite_float, print_json
from epg.graph.storage import load_map
from epg.tasks.answers import changes_answer


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("changes", help="list the places that changed since a stamp", description=__doc__)
    p.add_argument("map", type=existing_path, metavar="MAP.epg")
    p.add_argument("--since", type=finite_float(), default=0.0, metavar="STAMP",
                   help="seconds, as given to 'epg update --stamp' (default 0: every change)")
    add_json(p, "the changed nodes")
    return p


def run(args: argparse.Namespace) -> int:
    answer = changes_answer(load_map(Path(args.map)), args.since)
    if args.json:
        print_json(answer)
        return 0
    print(f"{answer['count']} nodes changed or appeared since {args.since:g}")
    for c in answer["changes"]:
        x, y, z = c["position"]
        print(f"  node {c['node']} {c['change']} at {c['stamp']:g}: ({x:.2f}, {y:.2f}, {z:.2f}), "
              f"first seen {c['first_seen']:g}, confirmed {c['confirmations']} times")
    return 0
