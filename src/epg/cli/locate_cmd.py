"""`epg locate MAP --image Q.jpg [--depth Q.png]`, `epg locate MAP --sequence DATASET --frame N`
(one frame, with its depth) or `epg locate MAP --sequence DATASET --frames A:B --method
bundle|icp-bundle`: where am I? (re-localization after a reboot).

The confidence is on one scale for every method: the share, in [0, 1], of the rank-weighted
candidate votes that agree with the estimate; the method's raw score (cosine, vote score)
is printed beside it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_device,
    add_json,
    add_k,
    add_reader_options,
    count,
    existing_path,
    float_list,
    frame_range,
    positive_float,
    print_json,
    reader_options,
)
from epg.cli.search_args import dataset_frame
from epg.data.detect import open_sequence
from epg.data.frame import read_rgb
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.graph.storage import load_map
from epg.presets import INDOOR, OUTDOOR
from epg.tasks.locate import METHODS, Location, locate_bundle, locate_frame, locate_image
from epg.tasks.profile import map_profile
from epg.tasks.query import NO_NODES, MapSearch


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("locate", help="re-localize an image or a short sequence in a map",
                       description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    p.add_argument("--image", type=existing_path, metavar="PATH", help="one query image")
    p.add_argument("--depth", type=existing_path, metavar="PATH",
                   help="its depth image (uint16 PNG; with a scene cloud: ICP refinement)")
    p.add_argument("--depth-scale", type=positive_float(), default=0.001,
                   help="depth units to metres (0.001)")
    p.add_argument("--intrinsics", type=float_list(4), metavar="FX,FY,CX,CY",
                   help="query camera (default: the map's camera)")
    p.add_argument("--sequence", type=existing_path, metavar="DATASET",
                   help="a posed sequence whose frames --frames form the bundle "
                        "(its poses serve as odometry)")
    p.add_argument("--frame", type=count(0), metavar="N",
                   help="locate frame N of --sequence alone (its image, and its depth for icp)")
    p.add_argument("--frames", type=frame_range, metavar="A:B", help="the bundle's frames of --sequence")
    p.add_argument("--stride", type=count(1), default=None,
                   help="use every STRIDE-th frame of A:B in the bundle (default: the map's profile)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="default (the map's profile): icp with depth and a scene cloud, else simple "
                        "for an image; icp-bundle or bundle likewise for a sequence")
    p.add_argument("--cloud", type=existing_path, metavar="CLOUD",
                   help="scene cloud for ICP (default: the one stored in the map)")
    add_k(p, None, "candidates per frame (K_c)", maximum=1000)
    p.add_argument("--sigma-xyz", type=positive_float(), default=None,
                   help=f"vote sigma, metres (default: the map's profile: the environment's, "
                        f"{INDOOR.sigma_xyz} indoor or {OUTDOOR.sigma_xyz} outdoor, scaled to its cell)")
    p.add_argument("--weighting", choices=["uniform", "rank", "score"], default=None,
                   help="vote weights (default: the map's profile); overriding a setting the verdict "
                        "depends on recalibrates it for this query")
    p.add_argument("--truth", action="store_true",
                   help="the sequence shares the map's world frame: also print the error of the estimate")
    add_device(p)
    add_json(p, "the estimate and its known/unknown verdict")
    add_reader_options(p)
    return p


def _report(location: Location, as_json: bool) -> None:
    out = location.to_json()
    if as_json:
        print_json(out)
        return
    estimate = location.estimate
    if estimate is None:
        print(location.verdict.line() if location.verdict else NO_NODES)
        return
    x, y, z = estimate.pose[:3, 3]
    print(f"method {estimate.method}: at ({x:.3f}, {y:.3f}, {z:.3f}) yaw {out['yaw_deg']:.1f} pitch "
          f"{out['pitch_deg']:.1f}, confidence {estimate.confidence:.2f} "
          f"({out['raw_score_kind']} {estimate.raw_score:.4g})"
          + (f", from node {estimate.node}" if estimate.node >= 0 else "")
          + (" (ICP refined)" if estimate.refined else ""))
    if location.verdict is not None:
        print(location.verdict.line())
    for key, value in location.details.items():
        print(f"  {key}: {value}")


def run(args: argparse.Namespace) -> int:
    if (args.image is None) == (args.sequence is None):
        raise EpgError("give either --image PATH, or --sequence DATASET with --frame N or --frames A:B")
    if args.sequence is not None and (args.frame is None) == (args.frames is None):
        raise EpgError("--sequence needs either --frame N (one frame) or --frames A:B (a bundle)")
    if args.sequence is None and (args.frame is not None or args.frames is not None):
        raise EpgError("--frame and --frames pick frames of --sequence DATASET; give it")
    search = MapSearch(load_map(args.map), device=args.device)
    if args.frame is not None:
        frame = dataset_frame(args.sequence, args.frame, reader_options(args))
        location = locate_frame(search, frame, args.method, args.k, args.cloud, args.truth)
    elif args.image is not None:
        intrinsics = None
        if args.intrinsics:
            base = search.graph.intrinsics(0)
            fx, fy, cx, cy = args.intrinsics
            intrinsics = Intrinsics(fx, fy, cx, cy, base.width, base.height)
        location = locate_image(search, read_rgb(args.image), args.depth, args.depth_scale, intrinsics,
                                args.method, args.k, args.cloud, image_id=str(args.image))
    else:
        profile = map_profile(search.graph)
        stride = args.stride or profile.stride
        with open_sequence(args.sequence, reader_options=reader_options(args)) as sequence:
            frames_range = args.frames or slice(None)
            table = sequence.pose_table().select(slice(frames_range.start, frames_range.stop, stride))
            if len(table) < 2:
                raise EpgError("the bundle needs at least 2 frames with poses (check --frames)",
                               args.sequence)
            frames = [sequence.frame(int(i)) for i in table.indices]
            print(f"bundle of {len(frames)} frames from {args.sequence}, "
                  f"{args.k or profile.candidates} candidates each", file=sys.stderr)
            location = locate_bundle(search, frames, table.poses, args.method, args.k,
                                     args.sigma_xyz, args.weighting, args.cloud, args.truth)
    _report(location, args.json)
    return 0
