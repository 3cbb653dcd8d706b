"""Where am I? One call per query kind, the same for `epg locate`, the HTTP API and Python.

- `locate_image` / `locate_frame`: one image or one dataset frame (simple: the top
  image-query node), optionally with depth (icp: every candidate refined by ICP against the
  map's scene cloud, best first);
- `locate_bundle`: a short posed sequence, odometry between its frames (bundle: Spatial
  Gaussian Votes; icp-bundle: candidates ICP-refined before voting).
Every setting (vote sigma, weighting, candidates, the default method for the inputs given)
comes from the map's re-localization profile (`epg.tasks.profile`) unless a caller overrides
a field. Every answer carries the map's verdict, calibrated under that profile: is this a
place the map has seen (`epg.tasks.verdict`)?
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.data.cloudfile import load_scene_cloud
from epg.data.frame import Frame
from epg.data.fusion import depth_size_problem
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import pose_errors, pose_yaw_pitch
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import SCENE_POINTS_KEY, graph_scene_cloud
from epg.tasks.align_views import ViewAlignment, bundle_views
from epg.tasks.icp import FrameClouds, IcpRefiner, frame_cloud
from epg.tasks.profile import RelocProfile, default_method, map_profile
from epg.tasks.query import NO_NODES, MapSearch
from epg.tasks.relocalize import (
    PoseEstimate,
    bundle_relocalize,
    set_confidences,
    simple_estimates,
)
from epg.tasks.schema import LocateAnswer
from epg.tasks.verdict import Verdict, assess

IMAGE_METHODS = ("simple", "icp")
BUNDLE_METHODS = ("bundle", "icp-bundle")
METHODS = (*IMAGE_METHODS, *BUNDLE_METHODS)


@dataclass
class Location:
    """An answer of `epg locate`: the best estimate and what it was made from."""

    estimate: PoseEstimate | None
    """None when the map has no nodes yet (the verdict is then unknown, saying so)."""
    up: tuple[float, float, float]
    details: dict[str, Any] = field(default_factory=dict)
    """Method-specific figures (alternatives, modes, refined candidates, the bundle's frame...)."""
    verdict: Verdict | None = None
    """`known` or not, with the statistic and the map's threshold."""
    profile: RelocProfile | None = None
    """The re-localization settings used (the map's profile, with any override)."""

    def to_json(self) -> LocateAnswer:
        """What `epg locate --json` prints (`epg.tasks.schema.LocateAnswer`)."""
        verdict = self.verdict.to_json() if self.verdict is not None else {}
        profile = {} if self.profile is None else {"reloc_profile": self.profile.to_dict()}
        if self.estimate is None:
            none = {"method": self.verdict.method if self.verdict else "simple", "confidence": 0.0,
                    "node": -1, "refined": False}
            return cast(LocateAnswer, none | verdict | profile | self.details)
        yaw, pitch = pose_yaw_pitch(self.estimate.pose, self.up)
        return cast(LocateAnswer, self.estimate.to_json() | {
            "yaw_deg": float(np.degrees(yaw[0])), "pitch_deg": float(np.degrees(pitch[0]))}
            | verdict | profile | self.details)


def no_nodes_location(search: MapSearch, method: str, profile: RelocProfile | None) -> Location:
    """The answer on a map without nodes (a new live map's first seconds): no estimate, the
    verdict unknown with the reason, not an error."""
    verdict = Verdict(False, 0.0, None, method, reason=NO_NODES,
                      rule="unknown: the map has no node to compare the query with")
    return Location(None, search.graph.grid.up, {}, verdict, profile)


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
                 method: str | None = None, k: int | None = None, cloud: str | Path | None = None,
                 image_id: str = "query", refiner: IcpRefiner | None = None,
                 profile: RelocProfile | None = None) -> Location:
    """Re-localize one RGB image (with its depth for `icp`: an image file, or metres [H, W]
    with NaN where invalid); default method: the profile's rule (icp with depth and a scene
    cloud, else simple). `refiner`: a scene refiner kept from an earlier call (a server
    preprocesses the scene once)."""
    height, width = image.shape[:2]
    camera = intrinsics or (search.graph.intrinsics(0) if len(search.graph) else  # no camera yet
                            Intrinsics(width, width, width / 2, height / 2, width, height))
    if isinstance(depth, np.ndarray):
        metres = depth
        frame = Frame(0, image_id, 0.0, np.eye(4), camera, Path(image_id), None, depth_scale,
                      image_loader=lambda: image, depth_loader=lambda: metres)
    else:
        frame = Frame(0, image_id, 0.0, np.eye(4), camera, Path(image_id),
                      None if depth is None else Path(depth), depth_scale, image_loader=lambda: image)
    return locate_frame(search, frame, method, k, cloud, refiner=refiner, profile=profile)


def _profile(search: MapSearch, profile: RelocProfile | None, **overrides: Any) -> RelocProfile:
    return (profile or map_profile(search.graph)).override(**overrides)


def _cloud_at_hand(search: MapSearch, cloud: str | Path | None, refiner: IcpRefiner | None) -> bool:
    return cloud is not None or refiner is not None or SCENE_POINTS_KEY in search.graph.extras


def locate_frame(search: MapSearch, frame: Frame, method: str | None = None, k: int | None = None,
                 cloud: str | Path | None = None, truth: bool = False,
                 refiner: IcpRefiner | None = None, profile: RelocProfile | None = None) -> Location:
    """Re-localize one frame (e.g. `--sequence DATASET --frame N`): its image, and for `icp`
    its depth against the scene cloud (default: the profile's rule, icp when the frame has
    depth and a cloud is at hand, else simple); `k` overrides the profile's candidates;
    `truth` adds the error against the frame's own pose."""
    settings = _profile(search, profile, candidates=k)
    has_depth = frame.depth_path is not None or frame.depth_loader is not None
    chosen, why = default_method(settings, False, has_depth, _cloud_at_hand(search, cloud, refiner))
    method = method or chosen
    if method not in IMAGE_METHODS:
        raise EpgError(f"method '{method}' needs a bundle of frames (a sequence), not one image")
    if method == "icp" and not has_depth:
        raise EpgError("method icp needs a depth image", frame.image_path)
    if not len(search.graph):
        return no_nodes_location(search, method, settings)
    image = frame.image()
    if method == "icp":
        depth = frame.depth()
        problem = None if depth is None else depth_size_problem(depth.shape, image.shape)
        if problem is not None:
            raise EpgError(f"the depth image ({problem}) does not go with the colour image",
                           frame.depth_path or frame.image_path)
    embedding = search.encoder("localization").encode([image])[0]
    estimates = simple_estimates(search, embedding, settings.candidates, settings.sigma_xyz)
    if method == "icp":
        refine_estimates(refiner or scene_refiner(search.graph, cloud), frame, estimates)
        set_confidences(estimates, settings.sigma_xyz)
    details: dict[str, Any] = {"alternatives": len(estimates) - 1}
    if method == chosen and has_depth and method == "simple":
        details["method_note"] = why
    if truth:
        dxyz, dang = pose_errors(estimates[0].pose, frame.pose)
        details["error_m"], details["error_deg"] = round(float(dxyz[0]), 4), round(float(dang[0]), 2)
    return Location(estimates[0], search.graph.grid.up, details,
                    assess(search.graph, estimates[0], settings), settings)


def locate_bundle(search: MapSearch, frames: Sequence[Frame], odometry: ArrayLike | None = None,
                  method: str | None = None, k: int | None = None, sigma_xyz: float | None = None,
                  weighting: str | None = None, cloud: str | Path | None = None,
                  truth: bool = False, refiner: IcpRefiner | None = None,
                  profile: RelocProfile | None = None) -> Location:
    """Re-localize a bundle of frames whose relative poses (`odometry`, default the frames' own
    poses) are known. Settings: the map's profile (`profile`), with `k` (candidates per
    frame), `sigma_xyz` and `weighting` overriding a field each; the verdict is then
    recalibrated for the changed profile. Default method: icp-bundle when every frame has
    depth and a scene cloud is at hand, else bundle. `truth` adds the estimate's error when
    those poses share the map's world."""
    if len(frames) < 2:
        raise EpgError("a bundle needs at least 2 frames with poses")
    settings = _profile(search, profile, candidates=k, sigma_xyz=sigma_xyz, weighting=weighting)
    has_depth = all(f.depth_path is not None or f.depth_loader is not None for f in frames)
    chosen, why = default_method(settings, True, has_depth, _cloud_at_hand(search, cloud, refiner))
    method = method or chosen
    if method not in BUNDLE_METHODS:
        raise EpgError(f"method '{method}' locates one image, not a bundle")
    if method == "icp-bundle" and not has_depth:
        raise EpgError("method icp-bundle needs a depth image for every frame")
    if not len(search.graph):
        return no_nodes_location(search, method, settings)
    poses = np.stack([f.pose for f in frames]) if odometry is None else np.asarray(odometry, np.float64)
    config = settings.bundle_config(len(frames))
    images = [f.image() for f in frames]
    embeddings = search.encoder("localization").encode(images)
    refine = None
    if method == "icp-bundle":
        scene = refiner or scene_refiner(search.graph, cloud)
        refine = FrameClouds(scene).bundle_refine(range(len(frames)), frames)
    result = bundle_relocalize(search, embeddings, poses, config, refine)
    details: dict[str, Any] = {"frame": frames[result.middle].frame_id, "modes": len(result.modes)}
    if method == chosen and has_depth and method == "bundle":
        details["method_note"] = why
    if method == "icp-bundle":
        details["refined_candidates"] = result.extra["refined"]
    views = _BundleViews(search.graph, images, [f.intrinsics for f in frames], poses, result.estimate.pose,
                         result.middle)
    verdict = assess(search.graph, result.estimate, settings, views)
    estimate = result.estimate
    if views.alignment is not None:
        details["views"] = views.alignment.to_json()
        if verdict.known and views.alignment.accepted:
            estimate = replace(estimate, pose=views.alignment.transform @ poses[result.middle])
            details["views"]["pose_from"] = "node images"
    if truth:
        dxyz, dang = pose_errors(estimate.pose, poses[result.middle])
        details["error_m"], details["error_deg"] = round(float(dxyz[0]), 4), round(float(dang[0]), 2)
    return Location(estimate, search.graph.grid.up, details, verdict, settings)


class _BundleViews:
    """`bundle_views` of one bundle's estimate, computed when the verdict first asks for it."""

    def __init__(self, graph: EmbeddingPoseGraph, images: list[NDArray[np.uint8]],
                 intrinsics: list[Intrinsics], odometry: NDArray[np.float64], pose: NDArray[np.float64],
                 middle: int) -> None:
        self.graph, self.images, self.intrinsics = graph, images, intrinsics
        self.odometry, self.pose, self.middle = odometry, pose, middle
        self.alignment: ViewAlignment | None = None
        self.asked = False

    def __call__(self) -> ViewAlignment | None:
        if not self.asked:
            self.alignment = bundle_views(self.graph, self.images, self.intrinsics, self.odometry, self.pose,
                                          self.middle)
            self.asked = True
        return self.alignment
