"""Recall@K on hand-made cases and the protocol's query filtering rules."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from epg.eval.recall import chance_recall, correct_at_k, covered_by_map, recall_at_k, thin_queries
from epg.geometry.poses import translation


def pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    T = translation([x, 0, 0])
    T[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    return T


class TestCorrectAtK:
    def test_first_correct_estimate_counts_from_its_rank(self) -> None:
        truth = pose(0)
        estimates = [pose(2), pose(1.5), pose(0.2), pose(0.1), pose(5)]
        assert correct_at_k(estimates, truth, 0.3, None) == {1: False, 5: True}
        assert correct_at_k(estimates[2:], truth, 0.3, None) == {1: True, 5: True}

    def test_angle_threshold(self) -> None:
        truth = pose(0)
        assert correct_at_k([pose(0.1, 40)], truth, 0.3, None)[1]
        assert not correct_at_k([pose(0.1, 40)], truth, 0.3, 30.0)[1]
        assert correct_at_k([pose(0.1, 25)], truth, 0.3, 30.0)[1]

    def test_no_estimate_is_wrong(self) -> None:
        assert correct_at_k(np.zeros((0, 4, 4)), pose(0), 1.0, None) == {1: False, 5: False}

    def test_recall_percent(self) -> None:
        assert recall_at_k([True, False, True, True]) == 75.0
        assert recall_at_k([]) == 0.0


class TestQuerySelection:
    def test_queries_far_from_every_node_are_dropped(self) -> None:
        queries = [pose(0), pose(0.7), pose(0.9), pose(5)]
        assert covered_by_map(queries, [pose(0)], 0.8).tolist() == [True, True, False, False]

    def test_pose_filter_needs_one_node_near_in_place_and_angle(self) -> None:
        nodes = [pose(0, 0), pose(2, 90)]
        queries = [pose(0.5, 20), pose(0.5, 90), pose(1.5, 90), pose(1.5, 0)]
        # the second query is near node 0 in place and node 1 in angle, but no node in both
        assert covered_by_map(queries, nodes, 0.8, 30.0).tolist() == [True, False, True, False]
        assert covered_by_map(queries, nodes, 0.8).tolist() == [True, True, True, True]

    def test_empty_map_covers_nothing(self) -> None:
        assert covered_by_map([pose(0)], np.zeros((0, 4, 4)), 0.8, 30.0).tolist() == [False]

    def test_thinning_keeps_poses_apart_in_place_or_direction(self) -> None:
        poses = [pose(0), pose(0.1), pose(0.1, 30), pose(0.35), pose(0.4), pose(0.2, 10)]
        kept = thin_queries(poses, 0.3, 20.0)
        # 0.1 is close and same way as 0; (0.1, 30 deg) differs in direction; 0.35 is far
        # enough; 0.4 is close to 0.35; (0.2, 10 deg) is close to 0 and 0.35 in both
        assert kept.tolist() == [0, 2, 3]


class TestChance:
    def test_chance_matches_the_fraction_of_good_nodes(self) -> None:
        nodes = [pose(x) for x in np.linspace(0, 9, 10)]
        truth = [pose(0)]
        assert chance_recall(nodes, truth, 0.5, None, 1, draws=4000) == pytest.approx(10, abs=1.5)
        assert chance_recall(nodes, truth, 0.5, None, 5, draws=2000) == pytest.approx(50, abs=3)
