"""`epg cloud DATASET -o CLOUD.ply|.npz`: the scene cloud for ICP and the redundancy index.

The dataset's mesh vertices when it ships one (ScanNet), else every N-th depth frame fused
on a voxel grid. `--fuse` fuses the depth even when a mesh exists.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import existing_path, frame_range, output_path
from epg.data.cloudfile import save_scene_cloud
from epg.data.detect import FORMATS, detect_format, open_sequence
from epg.data.fusion import fuse_scene_cloud, scene_cloud_for
from epg.errors import EpgError


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("cloud", help="fuse a scene point cloud from a dataset",
                       description=__doc__)
    p.add_argument("dataset", type=existing_path, metavar="DATASET")
    p.add_argument("-o", "--output", required=True, type=output_path, metavar="CLOUD.ply|.npz")
    p.add_argument("--format", default="auto", choices=["auto", *FORMATS],
                   help="dataset layout (default: detect it)")
    p.add_argument("--voxel", type=float, default=0.02, help="voxel size, metres (0.02)")
    p.add_argument("--frames", type=frame_range, metavar="A:B", help="frame indices A to B-1")
    p.add_argument("--every", type=int, default=5, help="fuse every N-th depth frame (5)")
    p.add_argument("--max-depth", type=float, default=4.0, help="ignore farther depth, metres (4)")
    p.add_argument("--min-frames", type=int, default=2,
                   help="keep voxels seen in at least this many fused frames (2)")
    p.add_argument("--fuse", action="store_true", help="fuse depth even when a mesh ships")
    return p


def run(args: argparse.Namespace) -> int:
    if args.output.suffix.lower() not in (".ply", ".npz"):
        raise EpgError("output must end in .ply or .npz", args.output)
    if args.voxel <= 0 or args.every < 1 or args.max_depth <= 0:
        raise EpgError("--voxel and --max-depth must be positive and --every at least 1")
    fmt = detect_format(args.dataset) if args.format == "auto" else args.format
    sequence = open_sequence(args.dataset, fmt)
    fuse = {"frames": args.frames, "every": args.every, "max_depth": args.max_depth,
            "min_frames": args.min_frames}
    cloud = (fuse_scene_cloud(sequence, voxel=args.voxel, **fuse) if args.fuse
             else scene_cloud_for(sequence, voxel=args.voxel, **fuse))
    save_scene_cloud(cloud, args.output)
    print(f"wrote {args.output}: {cloud.describe()}", file=sys.stderr)
    return 0
