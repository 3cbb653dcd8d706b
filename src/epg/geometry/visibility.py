"""Which scene points a camera sees: frustum tests, z-buffer or depth occlusion, set overlaps.

A view's visible set is the points that project inside its image, in front of the camera and
within `max_range`, and that are not occluded. Occlusion is tested against a coarse z-buffer of
the cloud itself rendered from the view: cells of about the size a point spacing covers at
`reference_depth` (6 px for a 2 cm cloud at fx 585, 15 px for 5 cm) hold the nearest depth, and
a point is visible when its depth is at most the cell's + `tolerance` + `relative_tolerance` *
depth. With the view's own depth image (`depths=`), the point must instead lie within that
tolerance of the measured depth. On RedKitchen the two agree on the overlaps within about 0.02
IoU on average. The redundancy index (`epg.eval.redundancy`) and "which one?" grouping
(`epg.tasks.disambiguate`) are both built on these sets.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.errors import ConfigError
from epg.geometry.camera import Intrinsics, project
from epg.geometry.points import key_centres, voxel_keys

if TYPE_CHECKING:
    from scipy import sparse


@dataclass(frozen=True)
class VisibilityConfig:
    """How a node's visible point set is decided (see the module docstring)."""

    max_range: float = 10.0
    """Points farther than this from the camera (metres, along the view axis) are not seen."""
    near: float = 0.05
    zbuffer_cell: int | None = None
    """Z-buffer cell size in image pixels; default: the point spacing seen at
    `reference_depth`, so a surface there fills its cells without gaps."""
    reference_depth: float = 2.0
    splat: int = 0
    """Radius (cells) of a minimum filter over the z-buffer that closes remaining gaps."""
    tolerance: float = 0.05
    relative_tolerance: float = 0.03

    def __post_init__(self) -> None:
        checks.positive("max_range", self.max_range)
        checks.non_negative("near", self.near)
        if not self.near < self.max_range:
            raise ConfigError(f"near ({self.near:g} m) must be less than max_range ({self.max_range:g} m)")
        if self.zbuffer_cell is not None:
            checks.count("zbuffer_cell", self.zbuffer_cell, 1, 4096)
        checks.positive("reference_depth", self.reference_depth)
        checks.count("splat", self.splat, 0, 64)
        checks.non_negative("tolerance", self.tolerance)
        checks.non_negative("relative_tolerance", self.relative_tolerance)

    def cell_pixels(self, intrinsics: Intrinsics, spacing: float | None) -> int:
        """The z-buffer cell size for a cloud whose points are `spacing` metres apart."""
        if self.zbuffer_cell is not None:
            return max(1, int(self.zbuffer_cell))
        if spacing is None:
            return 8
        focal = min(intrinsics.fx, intrinsics.fy)
        return int(np.clip(round(focal * spacing / self.reference_depth), 2, 32))

def point_spacing(points: ArrayLike, sample: int = 2000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on a random sample)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    probe = p[rng.choice(p.shape[0], min(sample, p.shape[0]), replace=False)]
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(p).query(probe, k=2)
    return float(np.median(dist[:, 1]))

class PointBlocks:
    """Points bucketed in cubic blocks, so a view only projects the blocks within its range."""

    def __init__(self, points: ArrayLike, block: float) -> None:
        self.points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        self.block = float(block)
        keys, inverse = np.unique(voxel_keys(self.points, block), return_inverse=True)
        self.order = np.argsort(inverse, kind="stable")
        counts = np.bincount(inverse, minlength=keys.size)
        self.starts = np.concatenate(([0], np.cumsum(counts)))
        self.centres = key_centres(keys, block)
        from scipy.spatial import cKDTree

        self.tree = cKDTree(self.centres) if keys.size else None

    def near(self, position: NDArray[np.float64], direction: NDArray[np.float64],
             radius: float) -> NDArray[np.int64]:
        """Indices of points in blocks within `radius` of `position`, not behind the camera."""
        if self.tree is None:
            return np.zeros(0, np.int64)
        half = self.block * math.sqrt(3) / 2
        blocks = np.asarray(self.tree.query_ball_point(position, radius + half), dtype=np.int64)
        if not blocks.size:
            return blocks
        blocks = blocks[(self.centres[blocks] - position) @ direction > -half]
        lengths = self.starts[blocks + 1] - self.starts[blocks]
        offsets = np.repeat(self.starts[blocks] - np.cumsum(lengths) + lengths, lengths)
        return self.order[np.arange(int(lengths.sum())) + offsets]


def in_view(points: ArrayLike, pose: ArrayLike, intrinsics: Intrinsics, near: float,
            far: float) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """(mask, pixels [M, 2], depths [M]): which world points lie inside the view frustum of a
    camera at `pose` between `near` (exclusive) and `far` (inclusive)."""
    uv, z = project(points, intrinsics, pose)
    inside = ((z > near) & (z <= far) & (uv[:, 0] >= 0) & (uv[:, 0] < intrinsics.width)
              & (uv[:, 1] >= 0) & (uv[:, 1] < intrinsics.height))
    return inside, uv, z


def frustum_samples(intrinsics: Intrinsics, near: float, far: float, count: int = 512,
                    seed: int = 0) -> NDArray[np.float64]:
    """Points [count, 3] in the camera frame, uniform in the volume of the view frustum."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, intrinsics.width, count)
    v = rng.uniform(0, intrinsics.height, count)
    z = np.cbrt(near**3 + rng.uniform(0, 1, count) * (far**3 - near**3))
    return np.stack([(u - intrinsics.cx) / intrinsics.fx * z,
                     (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)


def _in_view(points: NDArray[np.float64], pose: NDArray[np.float64], intr: Intrinsics,
             config: VisibilityConfig) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                                NDArray[np.float64]]:
    inside, uv, z = in_view(points, pose, intr, config.near, config.max_range)
    keep = np.flatnonzero(inside)
    return keep, uv[keep], z[keep]


def visible_points(points: ArrayLike, pose: ArrayLike, intrinsics: Intrinsics,
                   config: VisibilityConfig = VisibilityConfig(),
                   depth: NDArray[np.float32] | None = None,
                   depth_camera: Intrinsics | None = None,
                   spacing: float | None = None) -> NDArray[np.int64]:
    """Sorted indices of the `points` [M, 3] (world) that a camera at `pose` sees.

    Occlusion: the cloud's own z-buffer (cells sized from the point `spacing`, metres), or
    the measured `depth` image (metres, NaN invalid; `depth_camera` its intrinsics, default
    `intrinsics` scaled to its size) when given.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(pose, dtype=np.float64)
    keep, uv, z = _in_view(p, T, intrinsics, config)
    tol = config.tolerance + config.relative_tolerance * z
    if depth is not None:
        cam = depth_camera or (intrinsics if (intrinsics.width, intrinsics.height)
                               == (depth.shape[1], depth.shape[0])
                               else intrinsics.scaled(depth.shape[1], depth.shape[0]))
        duv, dz = project(p[keep], cam, T)
        col = np.clip(np.floor(duv[:, 0]).astype(np.int64), 0, depth.shape[1] - 1)
        row = np.clip(np.floor(duv[:, 1]).astype(np.int64), 0, depth.shape[0] - 1)
        measured = depth[row, col]
        with np.errstate(invalid="ignore"):
            ok = np.abs(dz - measured) <= tol
        return keep[ok]
    cell = config.cell_pixels(intrinsics, spacing)
    width = -(-intrinsics.width // cell)
    height = -(-intrinsics.height // cell)
    flat = (uv[:, 1] // cell).astype(np.int64) * width + (uv[:, 0] // cell).astype(np.int64)
    zbuf = np.full(width * height, np.inf)
    np.minimum.at(zbuf, flat, z)
    if config.splat > 0:
        from scipy.ndimage import minimum_filter

        zbuf = minimum_filter(zbuf.reshape(height, width), size=2 * config.splat + 1,
                              mode="nearest").reshape(-1)
    return keep[z <= zbuf[flat] + tol]

def visibility_matrix(points: ArrayLike, poses: ArrayLike,
                      intrinsics: Intrinsics | Sequence[Intrinsics],
                      config: VisibilityConfig = VisibilityConfig(),
                      depths: Sequence[NDArray[np.float32] | None] | None = None,
                      depth_cameras: Sequence[Intrinsics | None] | None = None,
                      blocks: PointBlocks | None = None,
                      spacing: float | None = None) -> sparse.csr_matrix:
    """Sparse boolean [N, M]: which of the M points each of the N poses sees.

    `depths` (one depth image or None per pose) switch occlusion to the measured depth;
    `depth_cameras` are their intrinsics (default: the pose's, scaled to the image size).
    `spacing` (metres between points; the cloud's voxel) defaults to `point_spacing`.
    """
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    n = T.shape[0]
    intr = [intrinsics] * n if isinstance(intrinsics, Intrinsics) else list(intrinsics)
    if len(intr) != n:
        raise ValueError(f"{len(intr)} intrinsics for {n} poses")
    index = blocks or PointBlocks(points, max(config.max_range / 4, 0.5))
    if spacing is None and config.zbuffer_cell is None:
        spacing = point_spacing(index.points)
    rows: list[NDArray[np.int64]] = []
    for k in range(n):
        position, direction = T[k, :3, 3], T[k, :3, 2]
        candidates = index.near(position, direction, config.max_range
                                * math.hypot(1.0, _half_diagonal_slope(intr[k])))
        depth = None if depths is None else depths[k]
        camera = None if depth_cameras is None else depth_cameras[k]
        seen = visible_points(index.points[candidates], T[k], intr[k], config, depth, camera,
                              spacing)
        rows.append(np.sort(candidates[seen]))
    indptr = np.concatenate(([0], np.cumsum([r.size for r in rows]))).astype(np.int64)
    indices = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    data = np.ones(indices.size, dtype=bool)
    from scipy import sparse

    return sparse.csr_matrix((data, indices, indptr), shape=(n, index.points.shape[0]))

def _half_diagonal_slope(intr: Intrinsics) -> float:
    """tan of the angle between the optical axis and the image corner farthest from it."""
    dx = max(intr.cx, intr.width - intr.cx) / intr.fx
    dy = max(intr.cy, intr.height - intr.cy) / intr.fy
    return math.hypot(dx, dy)

def overlap_matrix(visibility: sparse.spmatrix, chunk: int = 1024) -> sparse.csr_matrix:
    """IoU of the visible point sets of every pair of views, sparse [N, N], zero diagonal."""
    from scipy import sparse

    V = sparse.csr_matrix(visibility, dtype=np.int32)
    n = V.shape[0]
    sizes = np.asarray(V.sum(axis=1)).reshape(-1).astype(np.float64)
    Vt = V.T.tocsc()
    parts = []
    for a in range(0, max(n, 1), chunk):
        inter = (V[a:a + chunk] @ Vt).tocoo()
        rows = inter.row + a
        keep = rows != inter.col
        rows, cols, counts = rows[keep], inter.col[keep], inter.data[keep].astype(np.float64)
        iou = counts / (sizes[rows] + sizes[cols] - counts)
        parts.append((rows, cols, iou.astype(np.float32)))
    if not parts:
        return sparse.csr_matrix((n, n), dtype=np.float32)
    rows, cols, iou = (np.concatenate(x) for x in zip(*parts))
    return sparse.csr_matrix((iou, (rows, cols)), shape=(n, n))


def shared_fraction(visibility: sparse.spmatrix) -> NDArray[np.float64]:
    """Dense [N, N]: |A & B| / min(|A|, |B|) of every pair of visible sets, ones on the diagonal.

    Views of one object from two sides share little of the room, so IoU would split them;
    the share of the smaller set says they look at the same thing.
    """
    from scipy import sparse

    V = sparse.csr_matrix(visibility, dtype=np.float64)
    inter = (V @ V.T).toarray()
    sizes = np.asarray(V.sum(axis=1)).reshape(-1)
    overlap = inter / np.maximum(np.minimum(sizes[:, None], sizes[None]), 1.0)
    np.fill_diagonal(overlap, 1.0)
    return np.asarray(overlap)
