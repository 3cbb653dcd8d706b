"""Synthetic camera trajectories with ground truth, for benchmarks and tests."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation


def smooth_noise(rng: np.random.Generator, n: int, sigma_frames: float) -> NDArray[np.float64]:
    """Gaussian-smoothed white noise scaled to unit standard deviation (a head's slow wander)."""
    x = gaussian_filter1d(rng.normal(size=n), sigma_frames, mode="wrap")
    return x / max(float(x.std()), 1e-12)


def random_walk(n: int, rate_hz: float = 30.0, speed: float = 0.7, turn_deg_s: float = 40.0,
                bound: float = 5.0, seed: int = 0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A hand-held-like random walk (z up, OpenCV camera axes): poses [n, 4, 4], times [n].

    Heading and head yaw/pitch drift smoothly (integrated noise); the walker turns back towards
    the origin when it leaves a `bound` metre box, so it revisits places.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    heading = np.cumsum(np.radians(turn_deg_s) * smooth_noise(rng, n, 2.0 * rate_hz) * dt)
    free = np.cumsum(speed * dt * np.stack([np.cos(heading), np.sin(heading)], axis=1), axis=0)
    # fold the free walk into the box by mirror reflection: continuous, and it comes back
    u = np.mod(free + bound, 4 * bound)
    xy = bound - np.abs(u - 2 * bound)
    sign = np.where(u < 2 * bound, 1.0, -1.0)
    heading = np.arctan2(sign[:, 1] * np.sin(heading), sign[:, 0] * np.cos(heading))
    look_yaw = heading + np.radians(35) * smooth_noise(rng, n, 1.5 * rate_hz)
    look_pitch = np.radians(12) * smooth_noise(rng, n, 2.0 * rate_hz)
    z = 1.4 + 0.03 * np.sin(np.arange(n) * dt * 2 * np.pi * 1.8)
    forward_to_world = Rotation.from_euler("ZY", np.stack([look_yaw, -look_pitch], 1)).as_matrix()
    # columns: camera x (right), y (down), z (forward) in a frame where forward = +x, up = +z
    camera_axes = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = forward_to_world @ camera_axes
    poses[:, :3, 3] = np.column_stack([xy, z])
    return poses, np.arange(n, dtype=np.float64) * dt


def drifted(poses: NDArray[np.float64], scale: float = 1.02, yaw_deg_per_m: float = 0.5,
            up: ArrayLike = (0.0, 0.0, 1.0)) -> NDArray[np.float64]:
    """Odometry of a walk with drift: every step `scale` times too long and the heading
    turning `yaw_deg_per_m` per metre travelled (about `up`), from the walk's first pose: what
    a SLAM system's loop closure later corrects (tests and bench_correct inject it)."""
    steps = np.diff(poses[:, :3, 3], axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    return _integrated(poses, (scale - 1.0) * steps, np.radians(yaw_deg_per_m) * lengths, up)


def random_drift(poses: NDArray[np.float64], seed: int = 0, translation_pct: float = 2.0,
                 yaw_deg_per_m: float = 1.0, up: ArrayLike = (0.0, 0.0, 1.0),
                 scale_pct: float = 0.0) -> NDArray[np.float64]:
    """Odometry of a walk with seeded, realistic drift: a random walk in translation and yaw.

    Each step of length d (metres) gets a position error of `translation_pct` % of d, pointing
    along a direction that wanders slowly (smoothed noise, so errors add up like a wheel's
    slip or a visual odometry's scale drift rather than cancel), and a yaw error whose rate
    wanders within 0.5-1.5 x `yaw_deg_per_m` deg/m with a random sign (a gyro bias that
    changes). `scale_pct`: a systematic scale error besides, every step that much too long
    or too short (the sign seeded; a wheel radius or a monocular scale that is off). The
    errors are integrated from the first pose, turned with the accumulated heading: typical
    settings are 1-3 % and 0.5-2 deg/m (docs/design.md section 29)."""
    rng = np.random.default_rng(seed)
    steps = np.diff(poses[:, :3, 3], axis=0)
    lengths = np.linalg.norm(steps, axis=1)
    n = len(steps)
    if n == 0:
        return np.asarray(poses, dtype=np.float64).copy()
    arc = max(float(lengths.sum()), 1e-9)
    window = max(1.0, n / max(arc, 1.0))  # about a metre of steps
    axis = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    a, b = _plane_basis(axis)
    angle = rng.uniform(0, 2 * np.pi) + np.cumsum(smooth_noise(rng, n, 3 * window)) * (0.5 / window)
    direction = np.cos(angle)[:, None] * a + np.sin(angle)[:, None] * b
    errors = (translation_pct / 100.0) * lengths[:, None] * direction
    rate = rng.choice([-1.0, 1.0]) * np.clip(1.0 + 0.25 * smooth_noise(rng, n, 3 * window), 0.5, 1.5)
    if scale_pct:
        errors = errors + rng.choice([-1.0, 1.0]) * (scale_pct / 100.0) * steps
    return _integrated(poses, errors, np.radians(yaw_deg_per_m) * rate * lengths, axis)


def _plane_basis(axis: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(axis, a)


def _integrated(poses: NDArray[np.float64], step_errors: NDArray[np.float64],
                yaw_steps: NDArray[np.float64], up: ArrayLike) -> NDArray[np.float64]:
    """`poses` re-integrated with each step off by `step_errors` [n-1, 3] and the heading
    turned by the running sum of `yaw_steps` [n-1] radians about `up`."""
    steps = np.diff(poses[:, :3, 3], axis=0)
    heading = np.concatenate(([0.0], np.cumsum(yaw_steps)))
    axis = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    turn = Rotation.from_rotvec(heading[:, None] * axis[None]).as_matrix()
    out = np.asarray(poses, dtype=np.float64).copy()
    out[:, :3, :3] = turn @ poses[:, :3, :3]
    moved = np.einsum("nij,nj->ni", turn[1:], steps + step_errors)
    out[:, :3, 3] = poses[0, :3, 3] + np.concatenate((np.zeros((1, 3)), np.cumsum(moved, axis=0)))
    return out
