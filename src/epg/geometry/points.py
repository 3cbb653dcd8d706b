"""Point clouds: the scene cloud type, voxel keys, streaming voxel fusion, mesh sampling.

A scene cloud is what ICP aligns query depth against and what the redundancy index projects
into each node's view. Fusion streams: memory holds one running sum per occupied voxel, never
the raw points. Reading and writing cloud files is `epg.data.cloudfile`; fusing a dataset's
depth is `epg.data.fusion`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.errors import ConfigError

VOXEL_RANGE = (0.001, 10.0)
"""Voxel sizes (metres) a scene cloud may use: below 1 mm a room needs more voxels than exist."""
SCENE_CLOUD_VOXEL_M = 0.05
"""Voxel of a scene cloud when `--scene-cloud` names none (epg build, epg live), metres."""

_BITS = 21

_HALF = 1 << (_BITS - 1)

_MASK = (1 << _BITS) - 1

_MERGE_ROWS = 1 << 19
"""Pending per-frame voxel rows that trigger a merge into the running sums."""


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

def voxel_keys(points: NDArray[np.floating[Any]], voxel: float) -> NDArray[np.int64]:
    """One int64 per point naming its voxel (21 bits per axis: +-1 M voxels around the origin)."""
    checks.positive("voxel", voxel)
    scaled = np.floor(np.asarray(points, dtype=np.float64) / voxel)
    if scaled.size and not np.isfinite(scaled).all():
        raise ConfigError("points must be finite to be voxelised")
    if scaled.size and (scaled.min() < -_HALF or scaled.max() >= _HALF):
        raise ConfigError(f"points lie more than {_HALF * voxel:g} m from the origin; "
                         f"voxel {voxel:g} m cannot index them")
    ijk = scaled.astype(np.int64) + _HALF
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]

def key_centres(keys: NDArray[np.int64], voxel: float) -> NDArray[np.float64]:
    """Centres [K, 3] of the voxels named by `voxel_keys`."""
    ijk = np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1)
    return (ijk - _HALF + 0.5) * voxel

def _reduce(keys: NDArray[np.int64], sums: NDArray[np.float64], counts: NDArray[np.int64],
            frames: NDArray[np.int64]
            ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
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
        self.voxel = checks.in_range("voxel", voxel, *VOXEL_RANGE)
        self.keys = np.zeros(0, np.int64)
        self.sums: NDArray[np.float64] = np.zeros((0, 3))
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
            np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]), np.concatenate([p[3] for p in parts]))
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
