"""`epg verify MAP`: check a map file completely (header schema, every tensor's checksum,
finite poses and embeddings); exit 0 when intact, 2 when damaged."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import add_json, print_json
from epg.errors import MapFileError
from epg.graph.storage import load_map, verify_map
from epg.tasks.verdict import verdict_problem


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("verify", help="check a map file for damage", description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    add_json(p, "the report")
    return p


def run(args: argparse.Namespace) -> int:
    report = verify_map(args.map)
    warnings = [problem] if report.ok and (problem := verdict_problem(load_map(args.map))) else []
    if args.json:
        print_json({"file": str(report.path), "ok": report.ok, "format_version": report.format_version,
                    "tensors": report.tensors, "bytes": report.bytes, "problems": report.problems,
                    "notes": report.notes, "warnings": warnings, "seconds": round(report.seconds, 3)})
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if not report.ok:
        for problem in report.problems[1:]:
            print(f"  {problem}", file=sys.stderr)
        raise MapFileError(report.problems[0] + (f" (and {len(report.problems) - 1} more problems)"
                                                 if len(report.problems) > 1 else ""), args.map)
    if not args.json:
        print(f"{args.map}: ok ({report.tensors} tensors, {report.bytes / 1e6:.2f} MB checked in "
              f"{report.seconds:.2f} s, format {report.format_version})")
    return 0
