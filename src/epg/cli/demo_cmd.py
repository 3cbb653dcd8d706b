"""`epg demo [--out DIR]`: build a map of a generated world and show every capability in report.html."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from epg.cli.args import add_quiet
from epg.demo import run_demo


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="run every capability on a generated world (no data needed)",
                       description=__doc__)
    p.add_argument("-o", "--output", "--out", dest="out", type=Path, default=Path("epg-demo"),
                   metavar="DIR", help="where the world, the map and report.html go (default ./epg-demo)")
    add_quiet(p)
    return p


def run(args: argparse.Namespace) -> int:
    result = run_demo(args.out, progress=not args.quiet)
    total, cpu = sum(result.timings.values()), sum(result.cpu.values())
    print(f"demo finished in {total:.0f} s ({cpu:.0f} s of CPU); open the report: {result.report.resolve()}")
    return 0
