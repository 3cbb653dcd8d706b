"""The 5-D grid over positions and viewing directions (paper eq. 1-2, docs/design.md section 4).

Key `(i, j, k, l, m)`:
- position cell `(i, j, k) = floor(p / dl)`;
- pitch ring `l = floor(phi / dphi)`, clamped so the two rings holding the poles (the caps)
  are whole rings; caps are single cells (`m = 0`);
- yaw cell `m = floor(theta * n_l / (2 pi))` with `n_l = max(1, round(2 pi cos((l + 0.5) dphi)
  / dtheta))` equal cells per ring: the paper's `dtheta_l = dtheta cos((l + 0.5) dphi)` read
  as the width measured along the ring, so cells have about the same solid angle.

Cell centres: position `(ijk + 0.5) dl`; direction at pitch `(l + 0.5) dphi` and yaw
`(m + 0.5) 2 pi / n_l`, except caps, whose centre is the pole itself.

Centering score (higher is better, 0 is a pose exactly at the cell centre):
`score = -(|p - c_p| / dl + angle(d, c_d) / sqrt(dtheta * dphi))`, i.e. the distance to the
centre in units of the position cell plus the angle to the central direction in units of the
angular cell size.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.errors import ConfigError
from epg.geometry.poses import direction_from_yaw_pitch, normalize_vector, yaw_pitch
from epg.presets import INDOOR

KEY_FIELDS = ("i", "j", "k", "l", "m")
MAX_CELL_INDEX = 2**31 - 1
"""Keys are stored as int32: a position lies within this many cells of the origin."""


@dataclass(frozen=True)
class GridConfig:
    """Cell sizes of the 5-D grid and the gravity `up` it measures pitch against."""

    dl: float = INDOOR.dl
    """Position cell size in metres (default: the indoor preset's; builds take their
    environment's, `epg.presets`)."""
    dtheta_deg: float = 30.0
    """Yaw cell size in degrees, along the equator."""
    dphi_deg: float = 30.0
    """Pitch ring height in degrees."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World gravity up vector (unit)."""

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "dl", checks.positive("dl", self.dl, 1e6))
        except ConfigError:
            raise ConfigError(f"dl must be a positive length in metres, got {self.dl!r}") from None
        for name in ("dtheta_deg", "dphi_deg"):
            object.__setattr__(self, name, checks.in_range(name, getattr(self, name), 0, 180, low_open=True))
        up = checks.finite_vector("up", self.up, 3)
        try:
            object.__setattr__(self, "up", tuple(float(v) for v in normalize_vector(up, "up")))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None

    @property
    def dtheta(self) -> float:
        return math.radians(self.dtheta_deg)

    @property
    def dphi(self) -> float:
        return math.radians(self.dphi_deg)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"up": list(self.up)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridConfig:
        return cls(float(d["dl"]), float(d["dtheta_deg"]), float(d["dphi_deg"]),
                   tuple(float(v) for v in d["up"]))  # type: ignore[arg-type]


@dataclass(frozen=True)
class AngularPartition:
    """The rings of the direction sphere: pitch ring range and yaw cells per ring."""

    dphi: float
    dtheta: float
    l_min: int = field(init=False)
    l_max: int = field(init=False)
    cells_per_ring: NDArray[np.int64] = field(init=False, repr=False)
    """`cells_per_ring[l - l_min]`: number of yaw cells of ring l (1 for the caps)."""

    def __post_init__(self) -> None:
        half = math.pi / 2
        l_min = math.floor(-half / self.dphi + 1e-12)
        l_max = math.ceil(half / self.dphi - 1e-12) - 1
        rings = np.arange(l_min, l_max + 1)
        counts = np.maximum(
            1, np.round(2 * math.pi * np.cos((rings + 0.5) * self.dphi) / self.dtheta)
        ).astype(np.int64)
        counts[0] = counts[-1] = 1
        object.__setattr__(self, "l_min", l_min)
        object.__setattr__(self, "l_max", l_max)
        object.__setattr__(self, "cells_per_ring", counts)

    @property
    def num_cells(self) -> int:
        return int(self.cells_per_ring.sum())

    def ring_cells(self, l: ArrayLike) -> NDArray[np.int64]:
        """Yaw cells of ring(s) l."""
        return self.cells_per_ring[np.asarray(l, dtype=np.int64) - self.l_min]

    def ring_of(self, pitch: ArrayLike) -> NDArray[np.int64]:
        """Pitch ring of pitch angles (radians), caps clamped to whole rings."""
        l = np.floor(np.asarray(pitch, dtype=np.float64) / self.dphi).astype(np.int64)
        return np.clip(l, self.l_min, self.l_max)

    def cell_of(self, yaw: ArrayLike, pitch: ArrayLike) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(l, m) of directions given by yaw in [0, 2 pi) and pitch in [-pi/2, pi/2]."""
        l = self.ring_of(pitch)
        n = self.ring_cells(l)
        m = np.floor(np.asarray(yaw, dtype=np.float64) * n / (2 * math.pi)).astype(np.int64)
        return l, np.clip(m, 0, n - 1)

    def centre_angles(self, l: ArrayLike, m: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(yaw, pitch) of the central direction of cells (l, m); caps centre on the poles."""
        l = np.asarray(l, dtype=np.int64)
        n = self.ring_cells(l)
        yaw = (np.asarray(m, dtype=np.float64) + 0.5) * 2 * math.pi / n
        pitch = (l + 0.5) * self.dphi
        pitch = np.where(l == self.l_max, math.pi / 2, np.where(l == self.l_min, -math.pi / 2, pitch))
        return np.where(n == 1, 0.0, yaw), pitch


class Grid:
    """Vectorised keys, cell centres and centering scores for one GridConfig."""

    def __init__(self, config: GridConfig) -> None:
        self.config = config
        self.up = np.asarray(config.up, dtype=np.float64)
        self.angles = AngularPartition(config.dphi, config.dtheta)
        self.angular_unit = math.sqrt(config.dtheta * config.dphi)

    def keys(self, positions: ArrayLike, directions: ArrayLike) -> NDArray[np.int64]:
        """Keys [N, 5] of positions [N, 3] and unit viewing directions [N, 3]."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        yaw, pitch = yaw_pitch(directions, self.up)
        l, m = self.angles.cell_of(yaw, pitch)
        cells = np.floor(p / self.config.dl)
        if cells.size and not (np.isfinite(cells).all() and np.abs(cells).max() < MAX_CELL_INDEX):
            raise ConfigError(f"positions must be finite and within {MAX_CELL_INDEX * self.config.dl:.3g} m "
                              f"of the origin at dl {self.config.dl:g} m")
        keys = np.empty((p.shape[0], 5), dtype=np.int64)
        keys[:, :3] = cells
        keys[:, 3] = l
        keys[:, 4] = m
        return keys

    def pose_keys(self, poses: ArrayLike) -> NDArray[np.int64]:
        """Keys [N, 5] of poses T_world_cam [N, 4, 4]."""
        T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        return self.keys(T[:, :3, 3], T[:, :3, 2])

    def centres(self, keys: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centre positions [N, 3] and central unit directions [N, 3] of keys [N, 5]."""
        k = np.asarray(keys, dtype=np.int64).reshape(-1, 5)
        positions = (k[:, :3].astype(np.float64) + 0.5) * self.config.dl
        yaw, pitch = self.angles.centre_angles(k[:, 3], k[:, 4])
        return positions, direction_from_yaw_pitch(yaw, pitch, self.up)

    def centering_scores(self, positions: ArrayLike, directions: ArrayLike,
                         keys: ArrayLike | None = None) -> NDArray[np.float64]:
        """Centering score of each pose in its cell (see the module docstring)."""
        p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        k = self.keys(p, d) if keys is None else np.asarray(keys)
        c_pos, c_dir = self.centres(k)
        pos_err = np.linalg.norm(p - c_pos, axis=1) / self.config.dl
        ang = np.arctan2(np.linalg.norm(np.cross(d, c_dir), axis=1), np.einsum("ij,ij->i", d, c_dir))
        return -(pos_err + ang / self.angular_unit)
