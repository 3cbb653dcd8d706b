"""Scene point clouds: depth back-projection, voxel fusion, and cloud files (PLY, NPZ).

A scene cloud is what ICP aligns query depth against and what the redundancy index projects
into each node's view. It comes from the dataset's mesh when one ships (ScanNet
`*_vh_clean_2.ply`: its vertices) or is fused from the depth frames: every `every`-th frame is
back-projected with its pose and all points are averaged per voxel (centroid), keeping only
voxels seen in at least `min_frames` frames, which drops most flying pixels and moving things.
Fusion streams: memory holds one running sum per occupied voxel, never the raw points.
"""

from __future__ import annotations

import contextlib
import time
import zipfile
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.data.frame import Frame, Intrinsics, PosedSequence
from epg.errors import DatasetError, EpgError

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
_MERGE_ROWS = 1 << 19
"""Pending per-frame voxel rows that trigger a merge into the running sums."""

T = TypeVar("T")
_PLY_VOXEL = "epg voxel "

SCENE_POINTS_KEY = "scene_points"
"""`EmbeddingPoseGraph.extras` key of a scene cloud stored with a map (float32 [M, 3])."""
SCENE_VOXEL_KEY = "scene_voxel"
"""`extras` key of the voxel size (metres, float32 [1]) the stored cloud was made with."""


class CloudFileError(EpgError):
    """A scene cloud file is missing, of an unknown type, or holds no usable points."""


@dataclass
class SceneCloud:
    """A scene point cloud in world coordinates, with where it came from and what it cost."""

    points: NDArray[np.float32]
    """[M, 3] world coordinates, metres."""
    normals: NDArray[np.float32] | None = None
    """[M, 3] unit normals when the source had them (meshes), else None."""
    voxel: float | None = None
    """Voxel size (metres) the points were averaged on; None for raw vertices."""
    source: str = ""
    """What made it: `mesh PATH`, `fused N depth frames of ROOT`, `file PATH`."""
    build_seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    """Counts of the build (frames used, raw points, voxels before filtering...)."""

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.points.nbytes + (0 if self.normals is None else self.normals.nbytes))

    @property
    def extent(self) -> NDArray[np.float64]:
        """Size of the axis-aligned bounding box (metres), zeros for an empty cloud."""
        if not len(self):
            return np.zeros(3)
        return (self.points.max(axis=0) - self.points.min(axis=0)).astype(np.float64)

    def describe(self) -> str:
        voxel = f", voxel {self.voxel:g} m" if self.voxel else ""
        return (f"{len(self)} points{voxel}, {self.nbytes / 1e6:.1f} MB, extent "
                f"{' x '.join(f'{v:.2f}' for v in self.extent)} m, {self.build_seconds:.1f} s "
                f"({self.source})")


def depth_intrinsics(frame: Frame, depth_shape: tuple[int, ...]) -> Intrinsics:
    """Intrinsics of a frame's depth image (its own when the dataset has them), at its size."""
    intr = frame.depth_intrinsics or frame.intrinsics
    height, width = depth_shape[:2]
    return intr if (intr.width, intr.height) == (width, height) else intr.scaled(width, height)


def backproject(depth: ArrayLike, intrinsics: Intrinsics, pose: ArrayLike | None = None,
                stride: int = 1, max_depth: float | None = None) -> NDArray[np.float64]:
    """3-D points [M, 3] of the valid pixels of a metric depth image (NaN and <= 0 dropped).

    Camera frame (OpenCV axes) without `pose`, world frame with `pose` (T_world_cam). `stride`
    keeps every stride-th pixel in both directions; `max_depth` drops farther pixels.
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be a 2-D image, got shape {d.shape}")
    v, u = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    z = d[::stride, ::stride]
    keep = np.isfinite(z) & (z > 0)
    if max_depth is not None:
        keep &= z <= max_depth
    z = z[keep].astype(np.float64)
    pts = np.empty((z.size, 3))
    pts[:, 0] = (u[keep] - intrinsics.cx) * z / intrinsics.fx
    pts[:, 1] = (v[keep] - intrinsics.cy) * z / intrinsics.fy
    pts[:, 2] = z
    return pts if pose is None else transform_points(pts, pose)


def transform_points(points: ArrayLike, T: ArrayLike) -> NDArray[np.float64]:
    """`T` (4x4) applied to points [M, 3].

    Written as three column sums, not `points @ R.T`: a BLAS product with an inner dimension
    of 3 gains nothing from BLAS, and its threads made it 5-10x slower on a loaded 2-core box.
    """
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty_like(p)
    for i in range(3):
        out[:, i] = p[:, 0] * T[i, 0] + p[:, 1] * T[i, 1] + p[:, 2] * T[i, 2] + T[i, 3]
    return out


def project(points: ArrayLike, intrinsics: Intrinsics, pose: ArrayLike | None = None,
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Pixel coordinates [M, 2] (u, v) and camera depths [M] of points (world if `pose`)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pose is not None:
        p = transform_points(p, np.linalg.inv(np.asarray(pose, dtype=np.float64)))
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intrinsics.fx * p[:, 0] / z + intrinsics.cx,
                       intrinsics.fy * p[:, 1] / z + intrinsics.cy], axis=1)
    return uv, z


def voxel_keys(points: NDArray[np.floating[Any]], voxel: float) -> NDArray[np.int64]:
    """One int64 per point naming its voxel (21 bits per axis: +-1 M voxels around the origin)."""
    ijk = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64)
    if ijk.size and (ijk.min() < -_HALF or ijk.max() >= _HALF):
        raise ValueError(f"points lie more than {_HALF * voxel:g} m from the origin; "
                         f"voxel {voxel:g} m cannot index them")
    ijk += _HALF
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def key_centres(keys: NDArray[np.int64], voxel: float) -> NDArray[np.float64]:
    """Centres [K, 3] of the voxels named by `voxel_keys`."""
    ijk = np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1)
    return (ijk - _HALF + 0.5) * voxel


def _reduce(keys: NDArray[np.int64], sums: NDArray[np.float64], counts: NDArray[np.int64],
            frames: NDArray[np.int64]) -> tuple[NDArray[np.int64], ...]:
    """Rows with equal keys added together (keys sorted)."""
    unique, inverse = np.unique(keys, return_inverse=True)
    n = unique.size
    out = np.empty((n, 3))
    for a in range(3):
        out[:, a] = np.bincount(inverse, sums[:, a], n)
    return (unique, out, np.bincount(inverse, counts, n).astype(np.int64),
            np.bincount(inverse, frames, n).astype(np.int64))


def voxel_downsample(points: ArrayLike, voxel: float) -> NDArray[np.float64]:
    """Centroid of the points in each occupied voxel, ordered by voxel (deterministic)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if voxel <= 0:
        raise ValueError(f"voxel must be positive, got {voxel}")
    if not p.shape[0]:
        return p.copy()
    ones = np.ones(p.shape[0], np.int64)
    _, sums, counts, _ = _reduce(voxel_keys(p, voxel), p, ones, ones)
    return sums / counts[:, None]


class VoxelAccumulator:
    """Running per-voxel point sums, point counts and frame counts (streaming fusion)."""

    def __init__(self, voxel: float) -> None:
        if voxel <= 0:
            raise ValueError(f"voxel must be positive, got {voxel}")
        self.voxel = voxel
        self.keys = np.zeros(0, np.int64)
        self.sums = np.zeros((0, 3))
        self.counts = np.zeros(0, np.int64)
        self.frames = np.zeros(0, np.int64)
        self._pending: list[tuple[NDArray[Any], ...]] = []
        self._pending_rows = 0
        self.points_in = 0

    def add(self, points: NDArray[np.float64]) -> None:
        """Add one frame's world points (each voxel it touches counts one frame)."""
        if not points.shape[0]:
            return
        self.points_in += points.shape[0]
        ones = np.ones(points.shape[0], np.int64)
        keys, sums, counts, _ = _reduce(voxel_keys(points, self.voxel), points, ones, ones)
        self._pending.append((keys, sums, counts, np.ones(keys.size, np.int64)))
        self._pending_rows += keys.size
        if self._pending_rows >= max(_MERGE_ROWS, self.keys.size):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        parts = [(self.keys, self.sums, self.counts, self.frames), *self._pending]
        self.keys, self.sums, self.counts, self.frames = _reduce(
            *(np.concatenate([p[i] for p in parts]) for i in range(4)))
        self._pending, self._pending_rows = [], 0

    def centroids(self, min_frames: int = 1) -> NDArray[np.float64]:
        """Centroid of each voxel seen in at least `min_frames` frames."""
        self._merge()
        keep = self.frames >= min_frames
        return self.sums[keep] / self.counts[keep, None]

    @property
    def nbytes(self) -> int:
        self._merge()
        return int(self.keys.nbytes + self.sums.nbytes + self.counts.nbytes + self.frames.nbytes)


def auto_stride(intrinsics: Intrinsics, voxel: float, max_depth: float) -> int:
    """Largest pixel stride whose sample spacing at `max_depth` is still below one voxel."""
    return max(1, int(voxel * min(intrinsics.fx, intrinsics.fy) / max_depth))


def _frame_indices(sequence: PosedSequence, frames: slice | Sequence[int] | None,
                   every: int) -> list[int]:
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    table = sequence.pose_table()
    if frames is None or isinstance(frames, slice):
        indices = table.select(frames).indices
    else:
        usable = set(table.indices.tolist())
        indices = np.array([i for i in frames if int(i) in usable], dtype=np.int64)
    return [int(i) for i in indices[::every]]


def _prefetch(load: Callable[[int], T], items: Sequence[int], workers: int) -> Iterator[T]:
    """`load(item)` for each item in order, at most 2 * workers loads ahead (bounded memory)."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        window: deque[Future[T]] = deque()
        for item in items:
            window.append(pool.submit(load, item))
            if len(window) > 2 * max(1, workers):
                yield window.popleft().result()
        while window:
            yield window.popleft().result()


def fuse_scene_cloud(sequence: PosedSequence, frames: slice | Sequence[int] | None = None,
                     every: int = 5, voxel: float = 0.02, max_depth: float = 4.0,
                     stride: int | None = None, min_frames: int = 2,
                     offset: ArrayLike = (0.0, 0.0, 0.0), workers: int = 2) -> SceneCloud:
    """Fuse every `every`-th depth frame of `sequence` (within `frames`) into a voxel cloud.

    `stride` defaults to `auto_stride` (pixel spacing at `max_depth` below one voxel). Voxels
    seen in fewer than `min_frames` fused frames (at most all of them) are dropped (1 keeps
    everything): flying pixels and passing people rarely repeat. `offset` is
    added to the world coordinates (the sequence's offset in a multi-sequence map).
    """
    if not sequence.has_depth:
        raise DatasetError("the dataset has no depth images to fuse a scene cloud from; "
                           "give a mesh or a cloud file instead", sequence.root)
    start = time.perf_counter()
    indices = _frame_indices(sequence, frames, every)
    shift = np.asarray(offset, dtype=np.float64).reshape(3)
    acc = VoxelAccumulator(voxel)

    def load(index: int) -> tuple[Frame, NDArray[np.float32] | None]:
        frame = sequence.frame(index)
        return frame, frame.depth()

    used = 0
    for frame, depth in _prefetch(load, indices, workers):
        if depth is None:
            continue
        intr = depth_intrinsics(frame, depth.shape)
        step = stride or auto_stride(intr, voxel, max_depth)
        acc.add(backproject(depth, intr, frame.pose, step, max_depth) + shift)
        used += 1
    if used == 0:
        raise DatasetError("no depth frame in the selected range", sequence.root)
    points = acc.centroids(max(1, min(min_frames, used))).astype(np.float32)
    return SceneCloud(
        points=points, voxel=voxel,
        source=f"fused {used} depth frames of {sequence.root}",
        build_seconds=time.perf_counter() - start,
        info={"frames": used, "every": every, "max_depth": max_depth, "min_frames": min_frames,
              "raw_points": acc.points_in, "voxels": int(acc.keys.size),
              "accumulator_bytes": acc.nbytes})


def _ply_module() -> Any:
    try:
        import plyfile
    except ImportError:
        raise EpgError("reading and writing PLY clouds needs plyfile: "
                       "pip install 'epg[icp]' (or pip install plyfile)") from None
    return plyfile


def _read_ply(path: Path) -> tuple[NDArray[np.float32], NDArray[np.float32] | None, float | None]:
    plyfile = _ply_module()
    try:
        data = plyfile.PlyData.read(str(path))
    except FileNotFoundError:
        raise CloudFileError("file is missing", path) from None
    except Exception as e:
        raise CloudFileError(f"not a readable PLY file ({e})", path) from None
    if "vertex" not in data:
        raise CloudFileError("PLY file has no vertex element", path)
    vertex = data["vertex"].data
    names = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise CloudFileError("PLY vertices have no x, y, z properties", path)
    points = np.stack([vertex[a] for a in "xyz"], axis=1).astype(np.float32)
    normals = (np.stack([vertex[a] for a in ("nx", "ny", "nz")], axis=1).astype(np.float32)
               if {"nx", "ny", "nz"} <= set(names) else None)
    voxel = None
    for comment in data.comments:
        if comment.startswith(_PLY_VOXEL):
            with contextlib.suppress(ValueError):
                voxel = float(comment[len(_PLY_VOXEL):])
    return points, normals, voxel


def read_mesh_faces(path: Path) -> NDArray[np.int64] | None:
    """Triangles [F, 3] of a PLY mesh (polygons fanned into triangles), None without faces."""
    plyfile = _ply_module()
    data = plyfile.PlyData.read(str(path))
    if "face" not in data:
        return None
    face = data["face"].data
    name = next((n for n in ("vertex_indices", "vertex_index") if n in (face.dtype.names or ())), None)
    if name is None or len(face) == 0:
        return None
    triangles = [[poly[0], poly[i], poly[i + 1]] for poly in face[name] for i in range(1, len(poly) - 1)]
    return np.asarray(triangles, dtype=np.int64).reshape(-1, 3)


def sample_mesh_surface(vertices: ArrayLike, triangles: ArrayLike, spacing: float,
                        seed: int = 0) -> NDArray[np.float64]:
    """Points spread over the triangles, about one per `spacing`^2 of area (deterministic):
    a mesh's vertices alone say nothing about its large flat faces (walls of a box)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(triangles, dtype=np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    counts = np.ceil(area / spacing**2).astype(np.int64)
    rng = np.random.default_rng(seed)
    which = np.repeat(np.arange(len(tri)), counts)
    r1, r2 = rng.random(len(which)), rng.random(len(which))
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tri[which]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


def _write_ply(path: Path, points: NDArray[np.float32], normals: NDArray[np.float32] | None,
               comments: Iterable[str]) -> None:
    plyfile = _ply_module()
    fields = [(a, "f4") for a in "xyz"] + ([(a, "f4") for a in ("nx", "ny", "nz")]
                                            if normals is not None else [])
    vertex = np.empty(points.shape[0], dtype=fields)
    for i, a in enumerate("xyz"):
        vertex[a] = points[:, i]
    if normals is not None:
        for i, a in enumerate(("nx", "ny", "nz")):
            vertex[a] = normals[:, i]
    element = plyfile.PlyElement.describe(vertex, "vertex")
    plyfile.PlyData([element], text=False, comments=list(comments)).write(str(path))


def load_scene_cloud(path: str | Path, voxel: float | None = None) -> SceneCloud:
    """A cloud from a `.ply` (vertices of a mesh or point cloud) or a `.npz` saved by epg.

    With `voxel`, the points are averaged per voxel (meshes have uneven vertex density).
    """
    path = Path(path)
    start = time.perf_counter()
    if not path.is_file():
        raise CloudFileError("file is missing", path)
    stored_voxel: float | None = None
    suffix = path.suffix.lower()
    if suffix == ".ply":
        points, normals, stored_voxel = _read_ply(path)
    elif suffix == ".npz":
        if not zipfile.is_zipfile(path):
            raise CloudFileError("not an npz file (expected numpy's zip of arrays)", path)
        try:
            with np.load(path, allow_pickle=False) as data:
                if "points" not in data:
                    raise CloudFileError("npz file has no 'points' array", path)
                points = np.asarray(data["points"], dtype=np.float32)
                normals = np.asarray(data["normals"], np.float32) if "normals" in data else None
                stored_voxel = float(data["voxel"]) if "voxel" in data else None
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise CloudFileError(f"not a readable npz file ({e})", path) from None
    else:
        raise CloudFileError(f"unknown cloud file type '{path.suffix}' (expected .ply or .npz)", path)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudFileError(f"points have shape {points.shape}, expected (M, 3)", path)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise CloudFileError("cloud has no finite points", path)
    points = points[finite]
    normals = None if normals is None else normals[finite]
    if voxel is not None:
        points = voxel_downsample(points, voxel).astype(np.float32)
        normals = None
    return SceneCloud(points=points, normals=normals,
                      voxel=voxel if voxel is not None else stored_voxel,
                      source=f"file {path}", build_seconds=time.perf_counter() - start)


def save_scene_cloud(cloud: SceneCloud, path: str | Path) -> Path:
    """Write `cloud` to `.ply` (binary, float32 vertices) or `.npz` (points, normals, voxel)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        comments = [f"epg scene cloud: {cloud.source}"]
        if cloud.voxel is not None:
            comments.append(f"{_PLY_VOXEL}{cloud.voxel!r}")
        _write_ply(path, cloud.points, cloud.normals, comments)
    elif suffix == ".npz":
        arrays: dict[str, NDArray[Any]] = {"points": np.asarray(cloud.points, np.float32)}
        if cloud.normals is not None:
            arrays["normals"] = np.asarray(cloud.normals, np.float32)
        if cloud.voxel is not None:
            arrays["voxel"] = np.float64(cloud.voxel)
        np.savez(path, **arrays)
    else:
        raise CloudFileError(f"unknown cloud file type '{path.suffix}' (expected .ply or .npz)", path)
    return path


def scene_cloud_for(sequence: PosedSequence, voxel: float = 0.02,
                    offset: ArrayLike = (0.0, 0.0, 0.0), **fuse: Any) -> SceneCloud:
    """The dataset's mesh when it ships one (its vertices plus points sampled on its faces),
    else a cloud fused from its depth.

    Mesh points are averaged on `voxel` too (even density); the `fuse` options
    (`fuse_scene_cloud`'s frames, every, max_depth...) only apply to fusion.
    """
    mesh = sequence.scene_mesh_path
    if mesh is not None and Path(mesh).is_file():
        start = time.perf_counter()
        cloud = load_scene_cloud(mesh)
        surface = cloud.points.astype(np.float64)
        faces = read_mesh_faces(Path(mesh)) if Path(mesh).suffix.lower() == ".ply" else None
        if faces is not None:
            surface = np.concatenate([surface, sample_mesh_surface(surface, faces, voxel / 2)])
        points = voxel_downsample(surface + np.asarray(offset), voxel)
        return SceneCloud(points=points.astype(np.float32), voxel=voxel, source=f"mesh {mesh}",
                          build_seconds=time.perf_counter() - start,
                          info={"mesh_vertices": len(cloud)})
    return fuse_scene_cloud(sequence, voxel=voxel, offset=offset, **fuse)


def merge_clouds(clouds: Sequence[SceneCloud], voxel: float | None = None) -> SceneCloud:
    """One cloud of several (e.g. the sequences of a map), re-averaged on `voxel` if given."""
    if not clouds:
        raise ValueError("no clouds to merge")
    points = np.concatenate([c.points for c in clouds]).astype(np.float64)
    if voxel is not None:
        points = voxel_downsample(points, voxel)
    return SceneCloud(points=points.astype(np.float32), voxel=voxel or clouds[0].voxel,
                      source=" + ".join(c.source for c in clouds),
                      build_seconds=sum(c.build_seconds for c in clouds))


def attach_scene_cloud(graph: Any, cloud: SceneCloud) -> None:
    """Store `cloud` with a map (`graph.extras['scene_points']`, float32 [M, 3])."""
    graph.extras[SCENE_POINTS_KEY] = np.ascontiguousarray(cloud.points, dtype=np.float32)
    if cloud.voxel is not None:
        graph.extras[SCENE_VOXEL_KEY] = np.array([cloud.voxel], dtype=np.float32)


def graph_scene_cloud(graph: Any) -> SceneCloud | None:
    """The scene cloud stored with a map, or None when it has none."""
    points = graph.extras.get(SCENE_POINTS_KEY)
    if points is None:
        return None
    voxel = graph.extras.get(SCENE_VOXEL_KEY)
    return SceneCloud(points=np.asarray(points, dtype=np.float32),
                      voxel=None if voxel is None else float(np.asarray(voxel).reshape(-1)[0]),
                      source="stored with the map")
