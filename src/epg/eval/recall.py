"""Recall@K of pose estimates (paper Sec. V-D) and the query selection rules of the protocol."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from epg.geometry.poses import pose_errors


@dataclass(frozen=True)
class Thresholds:
    """An estimate is correct when within `*_m` metres (and `angle_deg`, when set)."""

    coarse_m: float = 0.8
    fine_m: float = 0.3
    angle_deg: float | None = None


def within(poses: ArrayLike, truth: ArrayLike, max_m: float, max_deg: float | None) -> NDArray[np.bool_]:
    """Which poses ([n, 4, 4]) are within `max_m` of `truth` and, when set, `max_deg` of rotation."""
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    dxyz, dang = pose_errors(P, np.repeat(np.asarray(truth, np.float64).reshape(1, 4, 4), len(P), 0))
    ok = dxyz <= max_m
    if max_deg is not None:
        ok &= dang <= max_deg
    return ok


def correct_at_k(estimates: ArrayLike, truth: ArrayLike, max_m: float, max_deg: float | None,
                 ks: tuple[int, ...] = (1, 5)) -> dict[int, bool]:
    """Whether one of the first k estimates ([n, 4, 4], best first) is within the thresholds."""
    ok = within(estimates, truth, max_m, max_deg)
    return {k: bool(ok[:k].any()) for k in ks}


def recall_at_k(correct: ArrayLike) -> float:
    """Percentage of queries marked correct."""
    c = np.asarray(correct, dtype=bool)
    return 100.0 * float(c.mean()) if c.size else 0.0


WILSON_Z95 = 1.959963984540054
"""Standard normal quantile of a two-sided 95 % interval."""


def wilson_interval(successes: int, trials: int, z: float = WILSON_Z95) -> tuple[float, float]:
    """Wilson score interval (percent, [lo, hi]) of a proportion of `successes` in `trials`.

    Unlike the normal approximation it stays inside [0, 100] and is not empty at 0 % or 100 %:
    10 correct queries of 10 give [72.2, 100], not "100.0". No trials give the whole [0, 100].
    """
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes} of {trials}")
    if trials == 0:
        return 0.0, 100.0
    p = successes / trials
    z2 = z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return 100.0 * lo, 100.0 * hi


def covered_by_map(query_poses: ArrayLike, map_poses: ArrayLike, max_m: float,
                   max_deg: float | None = None) -> NDArray[np.bool_]:
    """Queries with at least one map node within `max_m` and, when set, `max_deg` of rotation:
    the queries the map can answer under that threshold (the protocol drops the others)."""
    Q = np.asarray(query_poses, dtype=np.float64).reshape(-1, 4, 4)
    M = np.asarray(map_poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(M) == 0:
        return np.zeros(len(Q), bool)
    near = cKDTree(M[:, :3, 3]).query_ball_point(Q[:, :3, 3], max_m)
    return np.array([bool(within(M[n], T, max_m, max_deg).any()) for T, n in zip(Q, near, strict=True)],
                    dtype=bool)


def thin_queries(poses: ArrayLike, min_distance_m: float, min_angle_deg: float) -> NDArray[np.int64]:
    """Indices of queries kept in order so that every kept pair is at least `min_distance_m`
    apart or differs by at least `min_angle_deg` in viewing direction."""
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    kept: list[int] = []
    cos_limit = np.cos(np.radians(min_angle_deg))
    for i in range(len(T)):
        if kept:
            K = T[kept]
            close = np.linalg.norm(K[:, :3, 3] - T[i, :3, 3], axis=1) < min_distance_m
            same_way = K[:, :3, 2] @ T[i, :3, 2] > cos_limit
            if np.any(close & same_way):
                continue
        kept.append(i)
    return np.array(kept, dtype=np.int64)


def chance_recall(map_poses: ArrayLike, query_truth: ArrayLike, max_m: float, max_deg: float | None,
                  k: int, draws: int = 200, seed: int = 0) -> float:
    """Recall@k of k uniformly random map nodes per query, averaged over `draws` draws."""
    M = np.asarray(map_poses, dtype=np.float64).reshape(-1, 4, 4)
    Q = np.asarray(query_truth, dtype=np.float64).reshape(-1, 4, 4)
    if len(M) == 0 or len(Q) == 0:
        return 0.0
    ok = np.stack([within(M, T, max_m, max_deg) for T in Q])
    rng = np.random.default_rng(seed)
    hits = np.zeros(len(Q))
    for _ in range(draws):
        picks = np.stack([rng.choice(len(M), size=min(k, len(M)), replace=False) for _ in Q])
        hits += np.take_along_axis(ok, picks, axis=1).any(axis=1)
    return 100.0 * float(hits.mean() / draws)
