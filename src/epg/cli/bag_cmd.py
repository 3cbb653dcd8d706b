"""`epg bag info BAG`: what a ROS bag holds and what `epg build` would take from it."""

from __future__ import annotations

import argparse
from typing import Any

from epg.cli.args import add_json, add_reader_options, existing_path, print_json, reader_options
from epg.data.rosbag import bag_summary
from epg.errors import EpgError


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("bag", help="inspect a ROS 1 / ROS 2 bag", description=__doc__)
    inner = p.add_subparsers(dest="bag_command", metavar="COMMAND", required=True)
    info = inner.add_parser("info", help="topics, rates, the tf tree, what a build would use",
                            description=__doc__)
    info.add_argument("bag", type=existing_path, metavar="BAG",
                      help="a .bag, .mcap or .db3 file, or a ROS 2 bag folder")
    add_json(info, "the topics, tf tree and build plan")
    add_reader_options(info)
    return p


def run(args: argparse.Namespace) -> int:
    if args.bag_command != "info":  # pragma: no cover - argparse allows only info
        raise EpgError(f"unknown bag command '{args.bag_command}'")
    summary = bag_summary(args.bag, reader_options(args))
    if args.json:
        print_json(summary)
        return 0
    print(f"{summary['path']}  ({summary['storage']})")
    print(f"  time     {summary['start_s']:.3f} to {summary['end_s']:.3f} s "
          f"({summary['duration_s']:.2f} s)")
    width = max((len(t["topic"]) for t in summary["topics"]), default=5)
    print("  topics")
    for t in summary["topics"]:
        rate = f"{t['rate_hz']:.1f} Hz" if t["rate_hz"] else "-"
        print(f"    {t['topic']:<{width}}  {t['count']:>7}  {rate:>9}  {t['type']}")
    print("  tf tree" + ("" if summary["tf"]["tree"] else "  (no tf)"))
    for line in summary["tf"]["tree"]:
        print(f"    {line}")
    if "build" in summary:
        b = summary["build"]
        print(f"  epg build would use {b['frames']} frames ({b['frames_with_pose']} with a pose):")
        print(f"    camera from {b['camera']}")
        for note in b["notes"]:
            print(f"    {note}")
    else:
        print(f"  epg build cannot start: {summary['build_error']}")
    return 0
