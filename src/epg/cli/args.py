"""Argument types shared by the commands (parsed once, with argparse's own error messages)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


def float_list(n: int | tuple[int, ...]) -> Callable[[str], tuple[float, ...]]:
    """argparse type: comma-separated floats, e.g. `0,0,1` (n values, or one of the counts)."""
    counts = (n,) if isinstance(n, int) else n

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got '{text}'") from None
        if len(values) not in counts:
            want = " or ".join(str(c) for c in counts)
            raise argparse.ArgumentTypeError(f"expected {want} comma-separated numbers, got '{text}'")
        return values

    return parse


def frame_range(text: str) -> slice:
    """argparse type: `A:B` (B exclusive; either may be empty) selecting frame indices."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start = int(parts[0]) if parts[0] else None
        stop = int(parts[1]) if parts[1] else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a frame range A:B, got '{text}'") from None
    if start is not None and stop is not None and stop <= start:
        raise argparse.ArgumentTypeError(f"empty frame range '{text}'")
    return slice(start, stop)


def output_path(text: str) -> Path:
    """argparse type: a file to write whose folder must exist."""
    path = Path(text)
    if not path.parent.exists():
        raise argparse.ArgumentTypeError(f"{path}: folder '{path.parent}' does not exist")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: is a folder, expected a file name")
    return path


def output_folder(text: str) -> Path:
    """argparse type: a folder to create whose parent folder must exist."""
    path = Path(text)
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: folder '{path.parent}' does not exist")
    if path.is_file():
        raise argparse.ArgumentTypeError(f"{path}: is a file, expected a folder to create")
    return path


def existing_path(text: str) -> Path:
    """argparse type: a file or folder that must exist."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path}: no such file or folder")
    return path


def print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2)
    sys.stdout.write("\n")


def add_reader_options(parser: argparse.ArgumentParser) -> None:
    """The flags that tell a reader what to take from a dataset (ROS bags: topics and frames)."""
    from epg.data.options import DEFAULT_DEPTH_TOLERANCE_S

    g = parser.add_argument_group("ROS bags (chosen automatically when the bag leaves no doubt)")
    g.add_argument("--image-topic", metavar="TOPIC", help="colour Image or CompressedImage topic")
    g.add_argument("--depth-topic", metavar="TOPIC", help="depth Image topic (16UC1 mm, 32FC1 m), or 'none'")
    g.add_argument("--camera-info-topic", metavar="TOPIC", help="CameraInfo topic of the colour camera")
    g.add_argument("--pose-topic", metavar="TOPIC",
                   help="poses from this PoseStamped/PoseWithCovarianceStamped/Odometry topic, not tf")
    g.add_argument("--pose-frame", metavar="FRAME",
                   help="frame whose pose --pose-topic gives (default: Odometry's child, else the image's)")
    g.add_argument("--fixed-frame", metavar="FRAME",
                   help="world frame of the poses (default map, else odom, else the tf root)")
    g.add_argument("--camera-frame-is-body", action="store_true",
                   help="the image frame is a body frame (x forward, z up), not an *_optical_frame")
    g.add_argument("--depth-tolerance", type=float, default=DEFAULT_DEPTH_TOLERANCE_S, metavar="S",
                   help=f"largest colour/depth stamp difference, seconds ({DEFAULT_DEPTH_TOLERANCE_S})")


def reader_options(args: argparse.Namespace) -> Any:
    """The `ReaderOptions` of the flags added by `add_reader_options`."""
    from epg.data.options import ReaderOptions

    return ReaderOptions(image_topic=args.image_topic, depth_topic=args.depth_topic,
                         camera_info_topic=args.camera_info_topic, pose_topic=args.pose_topic,
                         pose_frame=args.pose_frame, fixed_frame=args.fixed_frame,
                         camera_frame_is_body=args.camera_frame_is_body,
                         depth_tolerance_s=args.depth_tolerance)
