"""Spatial Gaussian Votes on constructed poses: the known mode wins, outliers do not."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epg.geometry.poses import look_at, pose_errors
from epg.tasks.relocalize import (
    BundleConfig,
    bundle_estimate,
    distinct_modes,
    move_to_middle,
    vote_scores,
)


def walk(k: int, rng: np.random.Generator) -> np.ndarray:
    """A short smooth camera path (world poses) of k frames."""
    return np.stack([look_at([0.1 * i, 0.02 * i, 1.5], [0.1 * i + 3, 1.0, 1.2], [0, 0, 1])
                     for i in range(k)])


def jitter(T: np.ndarray, rng: np.random.Generator, xyz: float, deg: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += rng.normal(scale=xyz, size=3)
    out[:3, :3] = Rotation.from_rotvec(np.radians(deg) * rng.normal(size=3)).as_matrix() @ T[:3, :3]
    return out


class TestVoteMath:
    def test_candidates_equal_to_truth_all_vote_for_the_middle_pose(self) -> None:
        rng = np.random.default_rng(0)
        truth = walk(5, rng)
        odometry = np.linalg.inv(truth[0]) @ truth  # odometry in the first frame's coordinates
        votes = move_to_middle(truth[:, None], odometry, 2)
        np.testing.assert_allclose(votes[:, 0], np.repeat(truth[2][None], 5, 0), atol=1e-9)

    def test_vote_scores_count_neighbours(self) -> None:
        T = np.tile(np.eye(4), (3, 1, 1))
        T[2, :3, 3] = [10, 0, 0]
        s = vote_scores(T, 0.45, 20)
        assert s == pytest.approx([2, 2, 1], abs=1e-9)

    def test_known_mode_is_recovered_and_outliers_do_not_win(self) -> None:
        rng = np.random.default_rng(1)
        k_b, k_c = 15, 5
        truth = walk(k_b, rng)
        odometry = np.linalg.inv(truth[3]) @ truth
        candidates = np.empty((k_b, k_c, 4, 4))
        for i in range(k_b):
            # one near-correct candidate per frame (0.15 m, 5 deg noise), four wild outliers
            candidates[i, 0] = jitter(truth[i], rng, 0.15, 5)
            for j in range(1, k_c):
                candidates[i, j] = jitter(look_at(rng.uniform(-20, 20, 3), rng.uniform(-20, 20, 3),
                                                  [0, 0, 1]), rng, 0, 0)
        result = bundle_estimate(candidates, odometry, BundleConfig())
        dxyz, dang = pose_errors(result.estimate.pose, truth[k_b // 2])
        assert dxyz[0] < 0.3 and dang[0] < 10
        assert result.estimate.confidence > 3 * result.modes[1].confidence
        assert len(result.modes) == 5

    def test_consistent_wrong_place_beats_a_lone_right_candidate(self) -> None:
        rng = np.random.default_rng(2)
        truth = walk(7, rng)
        odometry = np.linalg.inv(truth[0]) @ truth
        elsewhere = truth + 0
        elsewhere[:, :3, 3] += [5, 5, 0]
        candidates = np.stack([elsewhere, elsewhere], axis=1)
        candidates[3, 1] = truth[3]
        result = bundle_estimate(candidates, odometry, BundleConfig(k_b=7, k_c=2))
        assert np.linalg.norm(result.estimate.pose[:3, 3] - elsewhere[3, :3, 3]) < 1e-6

    def test_missing_candidates_are_ignored(self) -> None:
        rng = np.random.default_rng(3)
        truth = walk(5, rng)
        candidates = truth[:, None].repeat(2, axis=1)
        candidates[:, 1] = np.nan
        result = bundle_estimate(candidates, truth, BundleConfig(k_b=5, k_c=2))
        assert result.votes.shape[0] == 5
        np.testing.assert_allclose(result.estimate.pose, truth[2], atol=1e-9)

    def test_mean_estimate_is_finer_than_the_best_vote(self) -> None:
        rng = np.random.default_rng(4)
        truth = walk(15, rng)
        candidates = np.stack([[jitter(T, rng, 0.15, 4) for _ in range(5)] for T in truth])
        best = bundle_estimate(candidates, truth, BundleConfig(estimate="best"))
        mean = bundle_estimate(candidates, truth, BundleConfig(estimate="mean"))
        err_best = pose_errors(best.estimate.pose, truth[7])[0][0]
        err_mean = pose_errors(mean.estimate.pose, truth[7])[0][0]
        assert err_mean < err_best and err_mean < 0.08


class TestModes:
    def test_non_maximum_suppression(self) -> None:
        votes = np.tile(np.eye(4), (4, 1, 1))
        votes[1, :3, 3] = [0.1, 0, 0]
        votes[2, :3, 3] = [3, 0, 0]
        votes[3, :3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # looks elsewhere
        taken = distinct_modes(votes, np.array([4.0, 3.0, 2.0, 1.0]), 5, 0.9, 40)
        assert taken == [0, 2, 3]


class TestWeighting:
    def test_rank_weights_let_each_frames_best_match_win(self) -> None:
        rng = np.random.default_rng(5)
        truth = walk(15, rng)
        elsewhere = truth.copy()
        elsewhere[:, :3, 3] += [4, 0, 0]
        candidates = np.stack([[jitter(T, rng, 0.05, 2), jitter(E, rng, 0.05, 2)]
                               for T, E in zip(truth, elsewhere)])
        config = BundleConfig(k_b=15, k_c=2, weighting="rank", estimate="best")
        result = bundle_estimate(candidates, truth, config)
        assert np.linalg.norm(result.estimate.pose[:3, 3] - truth[7, :3, 3]) < 0.3
        assert result.modes[1].confidence < 0.6 * result.estimate.confidence
