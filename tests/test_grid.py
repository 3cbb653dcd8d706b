"""The 5-D grid: keys, ring partition, centres and centering scores (property tests)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epg.geometry.grid import AngularPartition, Grid, GridConfig
from epg.geometry.poses import direction_from_yaw_pitch, yaw_pitch

cell_deg = st.sampled_from([10.0, 15.0, 20.0, 30.0, 40.0, 45.0, 60.0, 90.0])
ups = st.sampled_from([(0, 0, 1), (0, -1, 0), (0, 0, -1), (1, 1, 1), (0.3, -0.2, 0.9)])


def random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


class TestGridConfig:
    def test_defaults_are_the_papers_indoor_ones(self) -> None:
        g = GridConfig()
        assert (g.dl, g.dtheta, g.dphi) == (0.4, pytest.approx(math.pi / 6), pytest.approx(math.pi / 6))

    @pytest.mark.parametrize("kwargs", [{"dl": 0}, {"dl": -1}, {"dl": float("nan")},
                                        {"dtheta_deg": 0}, {"dphi_deg": 200},
                                        {"up": (0, 0, 0)}])
    def test_bad_values_are_refused(self, kwargs: dict) -> None:
        with pytest.raises(ValueError):
            GridConfig(**kwargs)

    def test_up_is_normalised_and_round_trips(self) -> None:
        g = GridConfig(up=(0, 0, 2))
        assert g.up == (0.0, 0.0, 1.0)
        assert GridConfig.from_dict(g.to_dict()) == g


class TestAngularPartition:
    @settings(max_examples=60, deadline=None)
    @given(dtheta=cell_deg, dphi=cell_deg)
    def test_cells_per_ring_follow_the_formula_with_single_cell_caps(self, dtheta: float,
                                                                     dphi: float) -> None:
        part = AngularPartition(math.radians(dphi), math.radians(dtheta))
        rings = np.arange(part.l_min, part.l_max + 1)
        assert part.ring_cells(part.l_min) == 1 and part.ring_cells(part.l_max) == 1
        for l in rings[1:-1]:
            expected = max(1, round(2 * math.pi * math.cos((l + 0.5) * math.radians(dphi))
                                    / math.radians(dtheta)))
            assert part.ring_cells(l) == expected
        assert part.l_min * math.radians(dphi) <= -math.pi / 2 + 1e-9
        assert (part.l_max + 1) * math.radians(dphi) >= math.pi / 2 - 1e-9

    def test_paper_partition_at_30_degrees(self) -> None:
        part = AngularPartition(math.pi / 6, math.pi / 6)
        assert (part.l_min, part.l_max) == (-3, 2)
        assert part.cells_per_ring.tolist() == [1, 8, 12, 12, 8, 1]

    @settings(max_examples=40, deadline=None)
    @given(dtheta=cell_deg, dphi=cell_deg, up=ups, seed=st.integers(0, 2**31 - 1))
    def test_every_direction_falls_in_exactly_one_cell(self, dtheta: float, dphi: float,
                                                       up: tuple, seed: int) -> None:
        grid = Grid(GridConfig(1.0, dtheta, dphi, up))
        d = random_unit(np.random.default_rng(seed), 2000)
        keys = grid.keys(np.zeros_like(d), d)
        part = grid.angles
        l, m = keys[:, 3], keys[:, 4]
        assert np.all((l >= part.l_min) & (l <= part.l_max))
        assert np.all((m >= 0) & (m < part.ring_cells(l)))
        yaw, pitch = yaw_pitch(d, grid.up)
        n = part.ring_cells(l)
        lo = np.maximum(l * part.dphi, -math.pi / 2) - 1e-12
        hi = np.minimum((l + 1) * part.dphi, math.pi / 2) + 1e-12
        assert np.all((pitch >= lo) & (pitch <= hi))
        assert np.all((yaw >= m * 2 * math.pi / n - 1e-12) & (yaw <= (m + 1) * 2 * math.pi / n + 1e-12))

    def test_the_cells_tile_the_sphere(self) -> None:
        grid = Grid(GridConfig(1.0, 30, 30))
        d = random_unit(np.random.default_rng(3), 200_000)
        keys = grid.keys(np.zeros_like(d), d)
        cells, counts = np.unique(keys[:, 3:], axis=0, return_counts=True)
        assert len(cells) == grid.angles.num_cells == 1 + 8 + 12 + 12 + 8 + 1
        ring = (cells[:, 0] > grid.angles.l_min) & (cells[:, 0] < grid.angles.l_max)
        # ring cells have about equal solid angle (the caps are whole, undivided rings)
        assert counts[ring].max() / counts[ring].min() < 1.25

    def test_poles_are_cap_cells(self) -> None:
        grid = Grid(GridConfig())
        keys = grid.keys(np.zeros((2, 3)), np.array([[0, 0, 1.0], [0, 0, -1.0]]))
        assert keys[:, 3].tolist() == [2, -3] and keys[:, 4].tolist() == [0, 0]


class TestGridKeys:
    @settings(max_examples=40, deadline=None)
    @given(dl=st.sampled_from([0.2, 0.4, 1.0, 2.0]), dtheta=cell_deg, dphi=cell_deg, up=ups,
           seed=st.integers(0, 2**31 - 1))
    def test_key_centre_key_round_trip(self, dl: float, dtheta: float, dphi: float, up: tuple,
                                       seed: int) -> None:
        grid = Grid(GridConfig(dl, dtheta, dphi, up))
        rng = np.random.default_rng(seed)
        keys = grid.keys(rng.uniform(-50, 50, size=(500, 3)), random_unit(rng, 500))
        p, d = grid.centres(keys)
        np.testing.assert_array_equal(grid.keys(p, d), keys)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)

    @settings(max_examples=30, deadline=None)
    @given(seed=st.integers(0, 2**31 - 1), up=ups)
    def test_keys_are_stable_under_tiny_noise_away_from_borders(self, seed: int, up: tuple) -> None:
        grid = Grid(GridConfig(0.4, 30, 30, up))
        rng = np.random.default_rng(seed)
        p = rng.uniform(-10, 10, size=(2000, 3))
        d = random_unit(rng, 2000)
        eps = 1e-7
        yaw, pitch = yaw_pitch(d, grid.up)
        part = grid.angles
        frac = p / grid.config.dl - np.floor(p / grid.config.dl)
        l = part.ring_of(pitch)
        n = part.ring_cells(l)
        yaw_frac = yaw * n / (2 * math.pi) % 1.0
        pitch_frac = (pitch / grid.config.dphi) % 1.0
        away = (np.all((frac > 1e-4) & (frac < 1 - 1e-4), axis=1)
                & ((n == 1) | ((yaw_frac > 1e-4) & (yaw_frac < 1 - 1e-4)))
                & (pitch_frac > 1e-4) & (pitch_frac < 1 - 1e-4))
        noisy_d = d + rng.normal(scale=eps, size=d.shape)
        noisy_d /= np.linalg.norm(noisy_d, axis=1, keepdims=True)
        noisy_p = p + rng.normal(scale=eps, size=p.shape)
        np.testing.assert_array_equal(grid.keys(noisy_p[away], noisy_d[away]),
                                      grid.keys(p[away], d[away]))
        assert away.mean() > 0.9

    def test_position_cells_are_floor_of_p_over_dl(self) -> None:
        grid = Grid(GridConfig(dl=0.5))
        keys = grid.keys(np.array([[0.1, -0.1, 1.49], [-1.0, 0.5, 0.0]]), np.array([[1.0, 0, 0]] * 2))
        assert keys[:, :3].tolist() == [[0, -1, 2], [-2, 1, 0]]

    def test_batched_keys_equal_one_at_a_time(self) -> None:
        """The vectorised path gives each row the key it gets alone, in any order (its speed is
        measured in benchmarks/bench_builder.py, not here)."""
        grid = Grid(GridConfig(dl=0.3, dtheta_deg=20.0, dphi_deg=25.0, up=(0.2, -0.1, 0.97)))
        rng = np.random.default_rng(0)
        p, d = rng.normal(scale=5.0, size=(3000, 3)), random_unit(rng, 3000)
        batched = grid.keys(p, d)
        alone = np.concatenate([grid.keys(p[i:i + 1], d[i:i + 1]) for i in range(0, 3000, 7)])
        np.testing.assert_array_equal(batched[::7], alone)
        order = rng.permutation(3000)
        np.testing.assert_array_equal(grid.keys(p[order], d[order]), batched[order])
        assert batched.dtype == np.int64 and len(np.unique(batched, axis=0)) > 1000

    def test_pose_keys_use_the_camera_z_axis(self) -> None:
        grid = Grid(GridConfig())
        T = np.eye(4)
        T[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # camera z (forward) along world +x
        key = grid.pose_keys(T[None])[0]
        yaw, pitch = yaw_pitch(np.array([[1.0, 0, 0]]), grid.up)
        assert key[3] == 0 and key[4] == 0 and yaw[0] == 0 and pitch[0] == 0


class TestCenteringScore:
    def test_the_centre_scores_zero_and_is_the_best(self) -> None:
        grid = Grid(GridConfig())
        rng = np.random.default_rng(1)
        keys = grid.keys(rng.uniform(-3, 3, (200, 3)), random_unit(rng, 200))
        p, d = grid.centres(keys)
        np.testing.assert_allclose(grid.centering_scores(p, d, keys), 0.0, atol=1e-9)
        off = p + rng.uniform(-0.05, 0.05, p.shape)
        assert np.all(grid.centering_scores(off, d, keys) < 0)

    def test_score_is_distance_in_cells_plus_angle_in_cells(self) -> None:
        grid = Grid(GridConfig(dl=1.0, dtheta_deg=30, dphi_deg=30))
        key = grid.keys(np.array([[0.5, 0.5, 0.5]]), direction_from_yaw_pitch([math.pi / 8], [0.25], grid.up))
        p, _ = grid.centres(key)
        tilt = direction_from_yaw_pitch([math.pi / 12], [math.radians(15) + 0.05], grid.up)
        score = grid.centering_scores(p + [0.1, 0, 0], tilt, key)[0]
        assert score == pytest.approx(-(0.1 + 0.05 / math.radians(30)), abs=1e-9)
