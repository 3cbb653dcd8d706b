"""`epg trajectory MAP|DATASET --out FILE [--format tum|kitti]`: write a map's node poses (or
a dataset's frame poses) as a trajectory that evo and `epg eval trajectory` read. A TUM row's
stamp is the source frame's stamp, or its frame index where the dataset has no stamps."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import add_output, existing_path
from epg.data.trajectory import DEFAULT_FORMAT, TRAJECTORY_FORMATS, write_trajectory
from epg.graph.storage import is_map_file, load_map
from epg.io.atomic import check_output
from epg.mapping.loops import dataset_trajectory, map_trajectory


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("trajectory", help="write a map's (or a dataset's) poses as TUM or KITTI",
                       description=__doc__)
    p.add_argument("source", type=existing_path, metavar="MAP.epg|DATASET")
    add_output(p, "FILE", also_out=True)
    p.add_argument("--format", choices=TRAJECTORY_FORMATS, default=DEFAULT_FORMAT)
    return p


def run(args: argparse.Namespace) -> int:
    check_output(args.output, [args.source], what="trajectory")
    if is_map_file(args.source):
        trajectory = map_trajectory(load_map(args.source, verify=True))
    else:
        from epg.data.detect import open_sequence

        trajectory = dataset_trajectory(open_sequence(args.source, "auto"))
    write_trajectory(trajectory, args.output, args.format)
    print(f"wrote {args.output}: {len(trajectory.stamps)} poses ({args.format})", file=sys.stderr)
    return 0
