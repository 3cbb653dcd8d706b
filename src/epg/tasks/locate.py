"""Where am I? One call per query kind, the same for `epg locate`, the HTTP API and Python.

- `locate_image` / `locate_frame`: one image or one dataset frame (simple: the top
  image-query node), optionally with depth (icp: every candidate refined by ICP against the
  map's scene cloud, best first);
- `locate_bundle`: a short posed sequence, odometry between its frames (bundle: Spatial
  Gaussian Votes; icp-bundle: candidates ICP-refined before voting).
The vote sigma follows the map's environment (`epg.presets`) unless given. Every answer
carries the map's verdict: is this a place the map has seen (`epg.tasks.verdict`)?
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.data.cloudfile import load_scene_cloud
from epg.data.frame import Frame
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import pose_errors, pose_yaw_pitch
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import SCENE_POINTS_KEY, graph_scene_cloud
from epg.presets import environment_of_build
from epg.tasks.icp import FrameClouds, IcpRefiner, frame_cloud
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import (
    BundleConfig,
    PoseEstimate,
    bundle_relocalize,
    set_confidences,
    simple_estimates,
)
from epg.tasks.verdict import Verdict, assess

IMAGE_METHODS = ("simple", "icp")
BUNDLE_METHODS = ("bundle", "icp-bundle")
METHODS = (*IMAGE_METHODS, *BUNDLE_METHODS)


@dataclass
class Location:
    """An answer of `epg locate`: the best estimate and what it was made from."""

    estimate: PoseEstimate
    up: tuple[float, float, float]
    details: dict[str, Any] = field(default_factory=dict)
    """Method-specific figures (alternatives, modes, refined candidates, the bundle's frame...)."""
    verdict: Verdict | None = None
    """`known` or not, with the statistic and the map's threshold."""

    def to_json(self) -> dict[str, Any]:
        yaw, pitch = pose_yaw_pitch(self.estimate.pose, self.up)
        verdict = self.verdict.to_json() if self.verdict is not None else {}
        return self.estimate.to_json() | {"yaw_deg": float(np.degrees(yaw[0])),
                                          "pitch_deg": float(np.degrees(pitch[0]))} | verdict | self.details


def bundle_sigma(graph: EmbeddingPoseGraph) -> float:
    """The vote position sigma of a map's environment (the one it records, else by its cell)."""
    return environment_of_build(graph.build, graph.grid.dl).sigma_xyz


def scene_refiner(graph: EmbeddingPoseGraph, cloud: str | Path | None = None) -> IcpRefiner:
    """An ICP refiner on the cloud file `cloud`, else on the scene cloud stored with the map."""
    scene = load_scene_cloud(cloud) if cloud else graph_scene_cloud(graph)
    if scene is None:
        raise EpgError("ICP needs a scene cloud: build the map with --scene-cloud, or pass a cloud "
                       "file (make one with 'epg cloud DATASET -o cloud.ply')")
    return IcpRefiner(scene.points)


def refine_estimates(refiner: IcpRefiner, frame: Frame, estimates: Sequence[PoseEstimate]) -> None:
    """ICP-refine each estimate in place from the frame's depth cloud (method becomes `icp`)."""
    prepared = refiner.prepare(frame_cloud(frame))
    results = refiner.refine_many(prepared, np.stack([e.pose for e in estimates]))
    for est, res in zip(estimates, results):
        est.pose, est.refined, est.method = res.pose, bool(res.accepted), "icp"


def locate_image(search: MapSearch, image: NDArray[np.uint8],
                 depth: str | Path | NDArray[np.float32] | None = None,
                 depth_scale: float = 0.001, intrinsics: Intrinsics | None = None,
                 method: str | None = None, k: int = 5, cloud: str | Path | None = None,
                 image_id: str = "query", refiner: IcpRefiner | None = None) -> Location:
    """Re-localize one RGB image (with its depth for `icp`: an image file, or metres [H, W]
    with NaN where invalid); default method: icp with depth, simple without. `refiner`: a
    scene refiner kept from an earlier call (a server preprocesses the scene once)."""
    method = method or ("icp" if depth is not None else "simple")
    if method == "icp" and depth is None:
        raise EpgError("method icp needs a depth image")
    camera = intrinsics or search.graph.intrinsics(0)
    if isinstance(depth, np.ndarray):
        metres = depth
        frame = Frame(0, image_id, 0.0, np.eye(4), camera, Path(image_id), None, depth_scale,
                      image_loader=lambda: image, depth_loader=lambda: metres)
    else:
        frame = Frame(0, image_id, 0.0, np.eye(4), camera, Path(image_id),
                      None if depth is None else Path(depth), depth_scale, image_loader=lambda: image)
    return locate_frame(search, frame, method, k, cloud, refiner=refiner)


def locate_frame(search: MapSearch, frame: Frame, method: str | None = None, k: int = 5,
                 cloud: str | Path | None = None, truth: bool = False,
                 refiner: IcpRefiner | None = None) -> Location:
    """Re-localize one frame (e.g. `--sequence DATASET --frame N`): its image, and for `icp`
    its depth against the scene cloud (default: icp when the frame has depth and a cloud is
    at hand, else simple); `truth` adds the error against the frame's own pose."""
    has_cloud = cloud is not None or refiner is not None or SCENE_POINTS_KEY in search.graph.extras
    has_depth = frame.depth_path is not None or frame.depth_loader is not None
    method = method or ("icp" if has_depth and has_cloud else "simple")
    if method not in IMAGE_METHODS:
        raise EpgError(f"method '{method}' needs a bundle of frames (a sequence), not one image")
    if k < 1:
        raise EpgError(f"k must be at least 1, got {k}")
    if method == "icp" and not has_depth:
        raise EpgError("method icp needs a depth image", frame.image_path)
    embedding = search.encoder("localization").encode([frame.image()])[0]
    sigma = bundle_sigma(search.graph)
    estimates = simple_estimates(search, embedding, k, sigma)
    if not estimates:
        raise EpgError("the map has no nodes")
    if method == "icp":
        refine_estimates(refiner or scene_refiner(search.graph, cloud), frame, estimates)
        set_confidences(estimates, sigma)
    details: dict[str, Any] = {"alternatives": len(estimates) - 1}
    if truth:
        dxyz, dang = pose_errors(estimates[0].pose, frame.pose)
        details["error_m"], details["error_deg"] = round(float(dxyz[0]), 4), round(float(dang[0]), 2)
    return Location(estimates[0], search.graph.grid.up, details, assess(search.graph, estimates[0]))


def locate_bundle(search: MapSearch, frames: Sequence[Frame], odometry: ArrayLike | None = None,
                  method: str = "bundle", k: int = 5, sigma_xyz: float | None = None,
                  weighting: str = "uniform", cloud: str | Path | None = None,
                  truth: bool = False, refiner: IcpRefiner | None = None) -> Location:
    """Re-localize a bundle of frames whose relative poses (`odometry`, default the frames' own
    poses) are known; `truth` adds the estimate's error when those poses share the map's world."""
    if method not in BUNDLE_METHODS:
        raise EpgError(f"method '{method}' locates one image, not a bundle")
    if len(frames) < 2:
        raise EpgError("a bundle needs at least 2 frames with poses")
    poses = np.stack([f.pose for f in frames]) if odometry is None else np.asarray(odometry, np.float64)
    config = replace(BundleConfig(), k_b=len(frames), k_c=k,
                     sigma_xyz=sigma_xyz if sigma_xyz is not None else bundle_sigma(search.graph),
                     weighting=weighting)
    embeddings = search.encoder("localization").encode([f.image() for f in frames])
    refine = None
    if method == "icp-bundle":
        scene = refiner or scene_refiner(search.graph, cloud)
        refine = FrameClouds(scene).bundle_refine(range(len(frames)), frames)
    result = bundle_relocalize(search, embeddings, poses, config, refine)
    details: dict[str, Any] = {"frame": frames[result.middle].frame_id, "modes": len(result.modes)}
    if method == "icp-bundle":
        details["refined_candidates"] = result.extra["refined"]
    if truth:
        dxyz, dang = pose_errors(result.estimate.pose, poses[result.middle])
        details["error_m"], details["error_deg"] = round(float(dxyz[0]), 4), round(float(dang[0]), 2)
    return Location(result.estimate, search.graph.grid.up, details,
                    assess(search.graph, result.estimate))
