"""`epg locate MAP --image Q.jpg [--depth Q.png]` or `epg locate MAP --sequence DATASET --frames A:B
--method bundle|icp-bundle`: where am I? (re-localization after a reboot)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from epg.cli.args import existing_path, float_list, frame_range, print_json
from epg.data.cloudfile import load_scene_cloud
from epg.data.detect import open_sequence
from epg.data.frame import Frame, read_rgb
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import pose_errors, pose_yaw_pitch
from epg.graph.scene import graph_scene_cloud
from epg.graph.storage import load_map
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import (
    INDOOR_SIGMA_XYZ,
    OUTDOOR_SIGMA_XYZ,
    BundleConfig,
    PoseEstimate,
    bundle_relocalize,
    simple_estimates,
)

METHODS = ("simple", "icp", "bundle", "icp-bundle")


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("locate", help="re-localize an image or a short sequence in a map",
                       description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    p.add_argument("--image", type=existing_path, metavar="PATH", help="one query image")
    p.add_argument("--depth", type=existing_path, metavar="PATH",
                   help="its depth image (uint16 PNG; with a scene cloud: ICP refinement)")
    p.add_argument("--depth-scale", type=float, default=0.001, help="depth units to metres (0.001)")
    p.add_argument("--intrinsics", type=float_list(4), metavar="FX,FY,CX,CY",
                   help="query camera (default: the map's camera)")
    p.add_argument("--sequence", type=existing_path, metavar="DATASET",
                   help="a posed sequence whose frames --frames form the bundle "
                        "(its poses serve as odometry)")
    p.add_argument("--frames", type=frame_range, metavar="A:B")
    p.add_argument("--stride", type=int, default=1,
                   help="use every STRIDE-th frame of A:B in the bundle (1)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="default: icp with --depth and a cloud, simple for an image, bundle for a sequence")
    p.add_argument("--cloud", type=existing_path, metavar="CLOUD",
                   help="scene cloud for ICP (default: the one stored in the map)")
    p.add_argument("-k", type=int, default=5, help="candidates per frame (K_c, 5)")
    p.add_argument("--sigma-xyz", type=float, default=None,
                   help=f"vote sigma, metres (default {INDOOR_SIGMA_XYZ} indoor, "
                        f"{OUTDOOR_SIGMA_XYZ} when the map's dl >= 1.5 m)")
    p.add_argument("--weighting", choices=["uniform", "rank"], default="uniform")
    p.add_argument("--truth", action="store_true",
                   help="the sequence shares the map's world frame: also print the error of the estimate")
    p.add_argument("--device", default=None)
    p.add_argument("--json", action="store_true")
    return p


def _refiner(graph: Any, cloud_path: Path | None) -> Any:
    from epg.tasks.icp import IcpRefiner

    cloud = load_scene_cloud(cloud_path) if cloud_path else graph_scene_cloud(graph)
    if cloud is None:
        raise EpgError("ICP needs a scene cloud: build the map with --scene-cloud, or pass --cloud FILE "
                       "(make one with 'epg cloud DATASET -o cloud.ply')")
    return IcpRefiner(cloud.points)


def _report(search: MapSearch, estimate: PoseEstimate, extra: dict[str, Any], as_json: bool) -> None:
    yaw, pitch = pose_yaw_pitch(estimate.pose, search.graph.grid.up)
    out = estimate.to_json() | {"yaw_deg": float(np.degrees(yaw[0])),
                                "pitch_deg": float(np.degrees(pitch[0]))}
    out |= extra
    if as_json:
        print_json(out)
        return
    x, y, z = estimate.pose[:3, 3]
    print(f"method {estimate.method}: at ({x:.3f}, {y:.3f}, {z:.3f}) yaw {out['yaw_deg']:.1f} pitch "
          f"{out['pitch_deg']:.1f}, confidence {estimate.confidence:.4g}"
          + (f", from node {estimate.node}" if estimate.node >= 0 else "")
          + (" (ICP refined)" if estimate.refined else ""))
    for key, value in extra.items():
        print(f"  {key}: {value}")


def run(args: argparse.Namespace) -> int:
    if (args.image is None) == (args.sequence is None):
        raise EpgError("give either --image PATH or --sequence DATASET --frames A:B")
    graph = load_map(args.map)
    search = MapSearch(graph, device=args.device)
    if args.image is not None:
        return _locate_image(args, search)
    return _locate_sequence(args, search)


def _locate_image(args: argparse.Namespace, search: MapSearch) -> int:
    method = args.method or ("icp" if args.depth else "simple")
    if method not in ("simple", "icp"):
        raise EpgError(f"--method {method} needs --sequence (a bundle of frames)")
    embedding = search.encoder("localization").encode([read_rgb(args.image)])[0]
    estimates = simple_estimates(search, embedding, args.k)
    if not estimates:
        raise EpgError("the map has no nodes")
    if method == "icp":
        if args.depth is None:
            raise EpgError("--method icp needs --depth")
        from epg.tasks.icp import frame_cloud

        intr = search.graph.intrinsics(0)
        if args.intrinsics:
            fx, fy, cx, cy = args.intrinsics
            intr = Intrinsics(fx, fy, cx, cy, intr.width, intr.height)
        frame = Frame(0, str(args.image), 0.0, np.eye(4), intr, args.image, args.depth, args.depth_scale)
        refiner = _refiner(search.graph, args.cloud)
        prepared = refiner.prepare(frame_cloud(frame))
        results = refiner.refine_many(prepared, np.stack([e.pose for e in estimates]))
        for est, res in zip(estimates, results):
            est.pose, est.refined, est.method = res.pose, bool(res.accepted), "icp"
    _report(search, estimates[0], {"alternatives": len(estimates) - 1}, args.json)
    return 0


def _locate_sequence(args: argparse.Namespace, search: MapSearch) -> int:
    method = args.method or "bundle"
    if method not in ("bundle", "icp-bundle"):
        raise EpgError(f"--method {method} locates one image; use --image")
    sequence = open_sequence(args.sequence)
    if args.stride < 1:
        raise EpgError(f"--stride must be at least 1, got {args.stride}")
    frames_range = args.frames or slice(None)
    table = sequence.pose_table().select(slice(frames_range.start, frames_range.stop, args.stride))
    if len(table) < 2:
        raise EpgError("the bundle needs at least 2 frames with poses (check --frames)", args.sequence)
    sigma = args.sigma_xyz or (OUTDOOR_SIGMA_XYZ if search.graph.grid.dl >= 1.5 else INDOOR_SIGMA_XYZ)
    config = replace(BundleConfig(), k_b=len(table), k_c=args.k, sigma_xyz=sigma, weighting=args.weighting)
    frames = [sequence.frame(int(i)) for i in table.indices]
    print(f"bundle of {len(frames)} frames from {args.sequence}, {args.k} candidates each", file=sys.stderr)
    embeddings = search.encoder("localization").encode([f.image() for f in frames])
    refine = None
    if method == "icp-bundle":
        from epg.tasks.icp import FrameClouds

        refine = FrameClouds(_refiner(search.graph, args.cloud)).bundle_refine(range(len(frames)), frames)

    result = bundle_relocalize(search, embeddings, table.poses, config, refine)
    extra: dict[str, Any] = {"frame": frames[result.middle].frame_id, "modes": len(result.modes)}
    if method == "icp-bundle":
        extra["refined_candidates"] = result.extra["refined"]
    if args.truth:
        dxyz, dang = pose_errors(result.estimate.pose, table.poses[result.middle])
        extra["error_m"], extra["error_deg"] = round(float(dxyz[0]), 4), round(float(dang[0]), 2)
    _report(search, result.estimate, extra, args.json)
    return 0
