"""`epg demo [--out DIR]`: build a map of a generated world and show every capability in report.html."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from epg.demo import run_demo


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="run every capability on a generated world (no data needed)",
                       description=__doc__)
    p.add_argument("--out", type=Path, default=Path("epg-demo"), metavar="DIR",
                   help="where the world, the map and report.html go (default ./epg-demo)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def run(args: argparse.Namespace) -> int:
    result = run_demo(args.out, progress=not args.quiet)
    total = sum(result.timings.values())
    print(f"demo finished in {total:.0f} s; open the report: {result.report.resolve()}")
    return 0
