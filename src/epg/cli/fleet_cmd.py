"""`epg fleet SESSION... -o MAP.epg --ray ADDRESS`: build a fleet's sessions (datasets, ROS
bags, live maps, built maps) in parallel on a Ray cluster, then merge them aligned into the
first session's frame (as `epg merge --align` would, one after another). `--policy` decides
both a revisit within a session and a cell two sessions share."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_device,
    add_flags,
    add_json,
    add_output,
    add_quiet,
    add_reader_options,
    settings_from_args,
)
from epg.cli.build_cmd import add_grid_flags
from epg.mapping.build import BuildSettings
from epg.tasks.fleet import build_fleet
from epg.tasks.settings import FleetSettings


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The flags of `epg fleet`: where to build and how to merge (`FleetSettings`), what every
    session shares (`BuildSettings`)."""
    p = sub.add_parser("fleet", help="build many sessions on a Ray cluster and merge them aligned",
                       description=__doc__)
    p.add_argument("sessions", nargs="+", type=Path, metavar="SESSION",
                   help="dataset folder, ROS bag, live map DIR/NAME.epg or built map; the first is "
                        "the reference frame")
    add_output(p, "MAP.epg")
    add_flags(p, FleetSettings, "address", "sessions_dir")
    add_flags(p, BuildSettings, "format", "frames")
    add_grid_flags(p)
    add_flags(p, BuildSettings, "semantic", "localization", "vocab", "scene_cloud")
    add_device(p)
    add_flags(p, BuildSettings, "batch_size")
    add_flags(p, FleetSettings, "align_scale", "unverified", "require_all")
    add_json(p, "the sessions and what the merge did with each")
    add_quiet(p)
    add_reader_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    def log(message: str) -> None:
        if not args.quiet or message.startswith("warning:"):
            print(message, file=sys.stderr)

    settings = settings_from_args(BuildSettings, args)
    result = build_fleet(args.sessions, args.output, settings, settings_from_args(FleetSettings, args),
                         log=log)
    if args.json:
        print(json.dumps(result.graph.build["fleet"], indent=2))
    merged = [s for s in result.sessions if s.state != "left out"]
    left = [s.name for s in result.sessions if s.state == "left out"]
    print(f"wrote {args.output}: {len(result.graph)} nodes from {len(merged)} of "
          f"{len(result.sessions)} sessions{' (left out: ' + ', '.join(left) + ')' if left else ''}; "
          f"built in {result.build_s:.1f} s on the cluster, merged in {result.merge_s:.1f} s",
          file=sys.stderr)
    return 0
