"""Trajectory error the way the SLAM field measures it (evo's definitions, docs/design.md
section 29).

APE: the estimate's poses matched to the reference's by stamp (within `max_diff` seconds, evo's
`associate_trajectories` default 0.01), aligned by Umeyama (SE(3), or Sim(3) with scale), and
the RMSE (and mean, median, max) of the position differences. RPE: over consecutive pose pairs
one metre apart along the estimate's path (evo's `filter_pairs_by_path`, `--delta 1
--delta_unit m`), the relative error `(Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`: its translation (metres
per metre travelled) and its rotation angle (degrees per metre). The library never imports evo;
a test checks these numbers against it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from itertools import pairwise
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from epg.data.trajectory import Trajectory
from epg.errors import EpgError
from epg.geometry.poses import rotation_angle

Alignment = Literal["se3", "sim3", "none"]
ALIGNMENTS: tuple[str, ...] = ("se3", "sim3", "none")
DEFAULT_ALIGNMENT: Alignment = "se3"
"""Rigid: what a stereo or RGB-D trajectory is aligned by (`epg eval trajectory --align`)."""
MAX_STAMP_DIFF_S = 0.01
"""Poses of the two trajectories this close in time are the same instant (evo's default)."""
RPE_DELTA_M = 1.0


@dataclass(frozen=True)
class TrajectoryError:
    """APE and RPE of an estimated trajectory against a reference."""

    matched: int
    alignment: str
    scale: float
    ape_rmse_m: float
    ape_mean_m: float
    ape_median_m: float
    ape_max_m: float
    rpe_pairs: int
    rpe_trans_rmse_m_per_m: float
    """RMSE of the relative translation error over 1 m segments (metres per metre)."""
    rpe_rot_rmse_deg_per_m: float
    """RMSE of the relative rotation angle over 1 m segments (degrees per metre)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def associate(estimate: Trajectory, reference: Trajectory, max_diff: float = MAX_STAMP_DIFF_S
              ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Rows of `estimate` and of `reference` at the same instants: each estimate stamp's
    nearest reference stamp within `max_diff`, each reference row used once."""
    ref = reference.stamps
    right = np.clip(np.searchsorted(ref, estimate.stamps), 0, len(ref) - 1)
    left = np.clip(right - 1, 0, len(ref) - 1)
    gap_left, gap_right = np.abs(ref[left] - estimate.stamps), np.abs(ref[right] - estimate.stamps)
    nearest = np.where(gap_left <= gap_right, left, right)
    close = np.abs(ref[nearest] - estimate.stamps) <= max_diff
    est_rows = np.flatnonzero(close)
    ref_rows, first = np.unique(nearest[close], return_index=True)
    return est_rows[first].astype(np.int64), ref_rows.astype(np.int64)


def umeyama(source: NDArray[np.float64], target: NDArray[np.float64], with_scale: bool
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Rotation R, translation t and scale c minimising |target - (c R source + t)|^2 (Umeyama
    1991, as evo computes it); EpgError when the points are degenerate (fewer than three, or
    all on one line)."""
    n = len(source)
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    sigma = float(np.sum((source - mean_s) ** 2)) / n
    cov = (target - mean_t).T @ (source - mean_s) / n
    u, d, vt = np.linalg.svd(cov)
    if n < 3 or np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise EpgError("the matched positions are degenerate (fewer than 3, or on one line): "
                       "they cannot be aligned")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    R = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s) / sigma) if with_scale else 1.0
    return R, mean_t - c * R @ mean_s, c


def aligned(estimate: NDArray[np.float64], reference: NDArray[np.float64], alignment: Alignment
            ) -> tuple[NDArray[np.float64], float]:
    """The estimate's poses [N, 4, 4] moved (and scaled for sim3) onto the reference's."""
    if alignment == "none":
        return estimate.copy(), 1.0
    R, t, c = umeyama(estimate[:, :3, 3], reference[:, :3, 3], alignment == "sim3")
    out = estimate.copy()
    out[:, :3, :3] = R @ estimate[:, :3, :3]
    out[:, :3, 3] = c * estimate[:, :3, 3] @ R.T + t
    return out, c


def path_pairs(poses: NDArray[np.float64], delta: float = RPE_DELTA_M) -> list[tuple[int, int]]:
    """Consecutive pose pairs `delta` metres apart along the path (evo's `filter_pairs_by_path`)."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    ids, travelled = [0], 0.0
    for i, step in enumerate(steps.tolist(), start=1):
        travelled += step
        if travelled >= delta:
            ids.append(i)
            travelled = 0.0
    return list(pairwise(ids))


def relative_errors(estimate: NDArray[np.float64], reference: NDArray[np.float64],
                    delta: float = RPE_DELTA_M) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Translation (metres) and rotation (degrees) of the RPE error poses over `delta` metres."""
    pairs = np.asarray(path_pairs(estimate, delta), dtype=np.int64).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    Q = np.linalg.inv(reference[i]) @ reference[j]
    P = np.linalg.inv(estimate[i]) @ estimate[j]
    E = np.linalg.inv(Q) @ P
    return np.linalg.norm(E[:, :3, 3], axis=1), np.degrees(rotation_angle(E[:, :3, :3]))


def trajectory_error(estimate: Trajectory, reference: Trajectory, alignment: Alignment = DEFAULT_ALIGNMENT,
                     max_diff: float = MAX_STAMP_DIFF_S) -> TrajectoryError:
    """APE and RPE of `estimate` against `reference` (module docstring)."""
    if alignment not in ALIGNMENTS:
        raise EpgError(f"unknown alignment {alignment!r} (one of {', '.join(ALIGNMENTS)})")
    est_rows, ref_rows = associate(estimate, reference, max_diff)
    if len(est_rows) < 3:
        raise EpgError(f"only {len(est_rows)} of the estimate's {len(estimate.stamps)} stamps match the "
                       f"reference's within {max_diff:g} s: are they the same sequence (and both TUM, "
                       "or both KITTI)?")
    ref = reference.poses[ref_rows]
    est, scale = aligned(estimate.poses[est_rows], ref, alignment)
    ape = np.linalg.norm(est[:, :3, 3] - ref[:, :3, 3], axis=1)
    trans, rot = relative_errors(est, ref)

    def rmse(v: NDArray[np.float64]) -> float:
        return float(np.sqrt(np.mean(v ** 2))) if len(v) else float("nan")

    return TrajectoryError(len(est_rows), alignment, scale, rmse(ape), float(ape.mean()),
                           float(np.median(ape)), float(ape.max()), len(trans), rmse(trans), rmse(rot))
