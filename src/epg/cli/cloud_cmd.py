"""`epg cloud DATASET -o CLOUD.ply|.npz`: the scene cloud for ICP and the redundancy index.

The dataset's mesh vertices when it ships one (ScanNet), else every N-th depth frame fused
on a voxel grid. `--fuse` fuses the depth even when a mesh exists.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import (
    add_output,
    add_reader_options,
    count,
    existing_path,
    float_in,
    frame_range,
    positive_float,
    reader_options,
)
from epg.data import fusion
from epg.data.detect import FORMATS
from epg.geometry.points import VOXEL_RANGE


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("cloud", help="fuse a scene point cloud from a dataset",
                       description=__doc__)
    p.add_argument("dataset", type=existing_path, metavar="DATASET")
    add_output(p, "CLOUD.ply|.npz")
    p.add_argument("--format", default="auto", choices=["auto", *FORMATS],
                   help="dataset layout (default: detect it)")
    p.add_argument("--voxel", type=float_in(*VOXEL_RANGE), default=0.02, help="voxel size, metres (0.02)")
    p.add_argument("--frames", type=frame_range, metavar="A:B", help="frame indices A to B-1")
    p.add_argument("--every", type=count(1), default=5, help="fuse every N-th depth frame (5)")
    p.add_argument("--max-depth", type=positive_float(1000.0), default=4.0,
                   help="ignore farther depth, metres (4)")
    p.add_argument("--min-frames", type=count(1), default=2,
                   help="keep voxels seen in at least this many fused frames (2)")
    p.add_argument("--fuse", action="store_true", help="fuse depth even when a mesh ships")
    add_reader_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    cloud = fusion.main(args.dataset, args.output, args.voxel, args.frames, args.every, args.max_depth,
                        args.min_frames, args.fuse, args.format, reader_options(args))
    print(f"wrote {args.output}: {cloud.describe()}", file=sys.stderr)
    return 0
