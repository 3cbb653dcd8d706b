"""ICP refinement of re-localization candidates against a scene cloud (paper Sec. IV-E).

An icp-bundle refines K_b x K_c = 75 candidate poses; doing 75 ICPs from scratch would
downsample the scene and estimate its covariances 75 times. Here the scene is preprocessed
once per `IcpRefiner` (one downsampled cloud, KD-tree, normals and covariances per stage),
each query frame's depth cloud once per frame (`prepare`, shared by its K_c candidates), and a
refinement is only the iterations.

Defaults (measured on 7-Scenes RedKitchen, queries perturbed by 0.1-0.5 m and 5-20 deg, see
`benchmarks/bench_icp.py`): GICP coarse-to-fine, a 0.2 m stage with correspondences up to
1.0 m (wide basin) then a 0.1 m stage up to 0.25 m, a few ms per refinement on one core.
Point-to-point ICP converges slowly and point-to-plane stops early from far guesses; VGICP
is fast but its basin is narrow on voxels this coarse (it finds correspondences only in the
voxel a point falls in), so it suits guesses within a few cm. `precise=True` adds a 0.05 m stage
(about 3x the time, ~0.5 cm closer to a fine ICP).

A refinement is accepted only if, after ICP, at least `min_fitness` of the source points lie
within `inlier_distance` of the scene (checked against the scene at half the final voxel)
and the pose moved at most `max_jump_m` / `max_jump_deg` from its initial guess; otherwise
`IcpResult.pose` is the unrefined guess, so a caller can always use `pose`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from epg.data.frame import Frame
from epg.data.fusion import auto_stride, depth_intrinsics
from epg.errors import EpgError
from epg.geometry.camera import backproject, transform_points
from epg.geometry.points import voxel_downsample
from epg.geometry.poses import pose_errors

Method = Literal["gicp", "vgicp", "icp", "plane"]
METHODS: tuple[str, ...] = ("gicp", "vgicp", "icp", "plane")
_REGISTRATION = {"gicp": "GICP", "icp": "ICP", "plane": "PLANE_ICP"}


def _small_gicp() -> Any:
    try:
        import small_gicp
    except ImportError:
        raise EpgError("ICP needs small_gicp: pip install 'epg[icp]'") from None
    return small_gicp


@dataclass(frozen=True)
class IcpStage:
    """One level of coarse-to-fine ICP: voxel size of both clouds, correspondence cut-off."""

    voxel: float
    max_correspondence: float


@dataclass
class IcpResult:
    """A refined pose, how well the query fits the scene there, and whether to trust it."""

    T: NDArray[np.float64]
    """T_world_cam after ICP."""
    T_init: NDArray[np.float64]
    fitness: float
    """Fraction of source points within `inlier_distance` of the scene."""
    rmse: float
    """RMS distance (metres) of those inlier points."""
    iterations: int
    converged: bool
    accepted: bool
    reason: str | None
    """Why the refinement was rejected (None when accepted)."""
    seconds: float

    @property
    def pose(self) -> NDArray[np.float64]:
        """The refined pose when accepted, else the initial guess."""
        return self.T if self.accepted else self.T_init

    @property
    def jump(self) -> tuple[float, float]:
        """Translation (metres) and rotation (degrees) from the guess to the refined pose."""
        dt, da = pose_errors(self.T, self.T_init)
        return float(dt[0]), float(da[0])


@dataclass
class PreparedCloud:
    """A query cloud downsampled (with covariances) for every stage of one refiner."""

    stages: list[Any]
    """small_gicp.PointCloud per stage."""
    check_points: NDArray[np.float64]
    """[K, 3] camera-frame points used for the fitness check (the final stage's)."""
    seconds: float

    @property
    def num_points(self) -> int:
        return int(self.check_points.shape[0])


def frame_cloud(frame: Frame, voxel: float = 0.05, stride: int | None = None,
                max_depth: float = 4.0) -> NDArray[np.float64]:
    """A frame's depth as camera-frame points [M, 3], voxel-averaged (the ICP query cloud).

    `stride` defaults to the coarsest pixel step that still samples every voxel at
    `max_depth`; a frame without depth raises EpgError.
    """
    depth = frame.depth()
    if depth is None:
        raise EpgError(f"frame {frame.frame_id} has no depth image; ICP needs depth")
    intr = depth_intrinsics(frame, depth.shape)
    step = stride or auto_stride(intr, voxel, max_depth)
    return voxel_downsample(backproject(depth, intr, None, step, max_depth), voxel)


class IcpRefiner:
    """Refines many pose guesses of query depth clouds against one preprocessed scene.

    `voxel` / `max_correspondence` set the final stage; with `coarse` a first stage at twice
    the voxel and four times the correspondence distance widens the basin of convergence.
    `stages` overrides both with explicit (voxel, max_correspondence) pairs, coarse first.
    `num_threads` is small_gicp's OpenMP team per call; keep 1 on a shared machine (2 threads
    on a loaded 2-core box were 18x slower than 1) and parallelise over frames instead.
    """

    def __init__(self, scene_points: ArrayLike, voxel: float = 0.1, max_correspondence: float = 0.25,
                 method: Method = "gicp", coarse: bool = True, precise: bool = False,
                 stages: Sequence[tuple[float, float]] | None = None, max_iterations: int = 20,
                 num_neighbors: int = 10, num_threads: int = 1, inlier_distance: float = 0.05,
                 min_fitness: float = 0.6, max_jump_m: float = 1.0,
                 max_jump_deg: float = 45.0) -> None:
        if method not in METHODS:
            raise EpgError(f"unknown ICP method '{method}' (choose from {', '.join(METHODS)})")
        self.sg = _small_gicp()
        if stages is None:
            levels = [(2 * voxel, 4 * max_correspondence)] if coarse else []
            levels.append((voxel, max_correspondence))
            if precise:
                levels.append((voxel / 2, max_correspondence / 2.5))
            stages = levels
        self.stages = [IcpStage(float(v), float(c)) for v, c in stages]
        if not self.stages or any(s.voxel <= 0 or s.max_correspondence <= 0 for s in self.stages):
            raise ValueError("ICP stages need positive voxel sizes and correspondence distances")
        self.method = method
        self.max_iterations = max_iterations
        self.num_neighbors = num_neighbors
        self.num_threads = num_threads
        self.inlier_distance = inlier_distance
        self.min_fitness = min_fitness
        self.max_jump_m = max_jump_m
        self.max_jump_deg = max_jump_deg

        start = time.perf_counter()
        points = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
        points = points[np.isfinite(points).all(axis=1)]
        if points.shape[0] < 10:
            raise EpgError(f"the scene cloud has {points.shape[0]} points; ICP needs a scene")
        self._targets: list[tuple[Any, Any]] = []
        for stage in self.stages:
            if method == "vgicp":
                cloud, _ = self.sg.preprocess_points(points, stage.voxel / 2, num_neighbors,
                                                     num_threads)
                voxelmap = self.sg.GaussianVoxelMap(stage.voxel)
                voxelmap.insert(cloud)
                self._targets.append((voxelmap, None))
            else:
                self._targets.append(self.sg.preprocess_points(points, stage.voxel, num_neighbors,
                                                               num_threads))
        check = voxel_downsample(points, self.stages[-1].voxel / 2)
        self._check_tree = cKDTree(check)
        self.target_sizes = [int(t[0].size()) for t in self._targets]
        self.preprocess_seconds = time.perf_counter() - start

    def prepare(self, points: ArrayLike) -> PreparedCloud:
        """Downsample a camera-frame query cloud and estimate its covariances, once per frame."""
        start = time.perf_counter()
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        clouds = [self.sg.preprocess_points(p, s.voxel, self.num_neighbors, self.num_threads)[0]
                  for s in self.stages]
        check = clouds[-1].points()[:, :3].copy() if clouds[-1].size() else np.zeros((0, 3))
        return PreparedCloud(clouds, check, time.perf_counter() - start)

    def _align(self, level: int, source: Any, T: NDArray[np.float64]) -> Any:
        stage = self.stages[level]
        target, tree = self._targets[level]
        common = {"max_correspondence_distance": stage.max_correspondence,
                  "num_threads": self.num_threads, "max_iterations": self.max_iterations}
        if self.method == "vgicp":
            return self.sg.align(target, source, T, **common)
        return self.sg.align(target, source, tree, T, registration_type=_REGISTRATION[self.method],
                             **common)

    def fit(self, source: PreparedCloud, T: ArrayLike) -> tuple[float, float]:
        """Fitness (inlier fraction) and inlier RMSE of `source` placed at pose `T`."""
        if not source.num_points:
            return 0.0, math.inf
        dist, _ = self._check_tree.query(transform_points(source.check_points, T),
                                         distance_upper_bound=self.inlier_distance)
        inliers = dist[np.isfinite(dist)]
        fitness = inliers.size / source.num_points
        rmse = float(np.sqrt(np.mean(inliers ** 2))) if inliers.size else math.inf
        return float(fitness), rmse

    def refine(self, source: PreparedCloud | ArrayLike, T_init: ArrayLike) -> IcpResult:
        """Refine one guess `T_init` (T_world_cam) of a query cloud (camera frame)."""
        prepared = source if isinstance(source, PreparedCloud) else self.prepare(source)
        start = time.perf_counter()
        T0 = np.asarray(T_init, dtype=np.float64).reshape(4, 4)
        T = T0.copy()
        iterations = 0
        converged = False
        if prepared.num_points:
            for level, cloud in enumerate(prepared.stages):
                result = self._align(level, cloud, T)
                T = np.asarray(result.T_target_source, dtype=np.float64)
                iterations += int(result.iterations)
                converged = bool(result.converged)
        fitness, rmse = self.fit(prepared, T)
        reason = None
        dt, da = (float(x[0]) for x in pose_errors(T, T0))
        if not prepared.num_points:
            reason = "the query cloud is empty"
        elif not np.isfinite(T).all():
            reason = "ICP diverged"
        elif fitness < self.min_fitness:
            reason = f"fitness {fitness:.2f} < {self.min_fitness:.2f}"
        elif dt > self.max_jump_m or da > self.max_jump_deg:
            reason = f"moved {dt:.2f} m / {da:.1f} deg from the guess"
        return IcpResult(T=T, T_init=T0, fitness=fitness, rmse=rmse, iterations=iterations,
                         converged=converged, accepted=reason is None, reason=reason,
                         seconds=time.perf_counter() - start)

    def refine_many(self, source: PreparedCloud | ArrayLike,
                    T_inits: ArrayLike) -> list[IcpResult]:
        """Refine several guesses [K, 4, 4] of one query cloud (preprocessed once)."""
        prepared = source if isinstance(source, PreparedCloud) else self.prepare(source)
        inits = np.asarray(T_inits, dtype=np.float64).reshape(-1, 4, 4)
        return [self.refine(prepared, T) for T in inits]


def align_scans(target_points: ArrayLike, source_points: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0),
                yaws_deg: Sequence[float] = (0.0, 90.0, 180.0, 270.0), voxel: float = 0.1,
                ) -> IcpResult:
    """The transform that puts a second scan of a room (`source`, its own world frame) onto the
    first (`target`): GICP from centroid-aligned starts rotated about `up` by each of `yaws_deg`
    (the paper's ScanNet pairing), keeping the best fit. Rescans share gravity, not heading."""
    from scipy.spatial.transform import Rotation

    target = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    source = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    refiner = IcpRefiner(target, voxel=voxel, max_correspondence=2.5 * voxel, min_fitness=0.0,
                         max_jump_m=math.inf, max_jump_deg=360.0, inlier_distance=voxel)
    prepared = refiner.prepare(source)
    axis = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    best: IcpResult | None = None
    for yaw in yaws_deg:
        R = Rotation.from_rotvec(np.radians(yaw) * axis).as_matrix()
        T0 = np.eye(4)
        T0[:3, :3] = R
        T0[:3, 3] = target.mean(axis=0) - R @ source.mean(axis=0)
        result = refiner.refine(prepared, T0)
        if best is None or result.fitness > best.fitness:
            best = result
    assert best is not None
    return best


class FrameClouds:
    """Query frames' depth clouds, each prepared once for `refiner` and kept by key: bundles
    share frames, and a frame's K_c candidates share its cloud."""

    def __init__(self, refiner: IcpRefiner, voxel: float = 0.05) -> None:
        self.refiner = refiner
        self.voxel = voxel
        self._prepared: dict[Hashable, PreparedCloud] = {}

    def refine(self, key: Hashable, frame: Frame | Callable[[], Frame], T_init: ArrayLike) -> IcpResult:
        """Refine a guess of frame `key` (`frame` is read only the first time the key is seen)."""
        if key not in self._prepared:
            loaded = frame if isinstance(frame, Frame) else frame()
            self._prepared[key] = self.refiner.prepare(frame_cloud(loaded, voxel=self.voxel))
        return self.refiner.refine(self._prepared[key], T_init)

    def bundle_refine(self, keys: Sequence[Hashable], frames: Sequence[Frame | Callable[[], Frame]],
                      ) -> Callable[[int, NDArray[np.float64]], tuple[NDArray[np.float64], bool]]:
        """The `refine` callback of `bundle_relocalize` for bundle frames `frames` (keys alike)."""
        def refine(i: int, initial: NDArray[np.float64]) -> tuple[NDArray[np.float64], bool]:
            result = self.refine(keys[i], frames[i], initial)
            return result.pose, bool(result.accepted)

        return refine
