"""A box-shaped room for geometry tests: its wall points, and exact depth images from inside."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from epg.data.memory import InMemorySequence
from epg.geometry.camera import Intrinsics
from epg.geometry.poses import look_at

LOW = np.array([0.013, 0.029, 0.007])
"""Off the origin so no wall lies on a voxel boundary (that degenerates voxel-based ICP)."""
HIGH = LOW + [4.0, 4.0, 3.0]
UP = (0.0, 0.0, 1.0)
CAMERA = Intrinsics(100.0, 100.0, 80.0, 60.0, 160, 120)


def room_points(spacing: float = 0.05) -> NDArray[np.float64]:
    """Points on the six faces of the room, `spacing` apart (cell centres of each face)."""
    faces = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ua = np.arange(LOW[a] + spacing / 2, HIGH[a], spacing)
        ub = np.arange(LOW[b] + spacing / 2, HIGH[b], spacing)
        ga, gb = np.meshgrid(ua, ub, indexing="ij")
        for wall in (LOW[axis], HIGH[axis]):
            face = np.empty((ga.size, 3))
            face[:, axis], face[:, a], face[:, b] = wall, ga.ravel(), gb.ravel()
            faces.append(face)
    return np.concatenate(faces)


def room_depth(pose: NDArray[np.float64], intr: Intrinsics = CAMERA) -> NDArray[np.float32]:
    """Exact depth image (metres) of the room's walls seen from `pose` inside it."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy,
                     np.ones(u.shape)], axis=-1).reshape(-1, 3)
    d = rays @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (HIGH - o) / d, (LOW - o) / d)
    t[~np.isfinite(t)] = np.inf
    return t.min(axis=1).reshape(intr.height, intr.width).astype(np.float32)


def camera(position: tuple[float, float, float], target: tuple[float, float, float]
           ) -> NDArray[np.float64]:
    return look_at(position, target, UP)


def room_sequence(n: int = 40) -> InMemorySequence:
    """A camera turning once around the room's centre, with exact depth."""
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poses = np.stack([camera((2 + 0.5 * np.cos(a), 2 + 0.5 * np.sin(a), 1.5),
                             (2 + 3 * np.cos(a), 2 + 3 * np.sin(a), 1.0)) for a in angles])
    return InMemorySequence(poses, np.arange(n) / 2.0, lambda i: np.zeros((120, 160, 3), np.uint8),
                            CAMERA, up=UP, name="boxroom", depth=lambda i: room_depth(poses[i]))
