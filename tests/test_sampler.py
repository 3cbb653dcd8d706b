"""The streaming cell sampler: visits, best-centred frames, revisits and policies."""

from __future__ import annotations

import numpy as np
import pytest

from epg.geometry.grid import Grid, GridConfig
from epg.geometry.poses import look_at
from epg.geometry.trajectory import random_walk
from epg.mapping.sampler import CellSampler, final_selection

GRID = Grid(GridConfig(dl=1.0, dtheta_deg=30, dphi_deg=30))


def poses_at(xs: list[float]) -> np.ndarray:
    """Cameras at (x, 0.5, 0.5) all looking along +y (one direction cell)."""
    return np.stack([look_at([x, 0.5, 0.5], [x, 10.5, 0.5], [0, 0, 1]) for x in xs])


def run(sampler: CellSampler, poses: np.ndarray, times: np.ndarray, chunk: int = 10**9) -> list:
    writes = []
    for a in range(0, len(poses), chunk):
        writes += sampler.push(poses[a:a + chunk], times[a:a + chunk])
    return writes + sampler.close()


class TestVisits:
    def test_one_write_per_visit_with_the_best_centred_frame(self) -> None:
        xs = [0.1, 0.45, 0.9, 1.2, 1.5, 1.95]
        writes = run(CellSampler(GRID), poses_at(xs), np.arange(6.0))
        assert [w.key[0] for w in writes] == [0, 1]
        assert [w.frame for w in writes] == [1, 4]  # x = 0.45 and 1.5 are closest to centres
        assert [w.exit_time for w in writes] == [2.0, 5.0]

    def test_encoding_happens_on_exit_and_the_last_visit_is_flushed(self) -> None:
        sampler = CellSampler(GRID)
        assert sampler.push(poses_at([0.5, 0.6]), [0, 1]) == []
        assert [w.key[0] for w in sampler.push(poses_at([1.5]), [2])] == [0]
        assert [w.key[0] for w in sampler.close()] == [1]
        assert sampler.close() == []

    @pytest.mark.parametrize("chunk", [1, 7, 64, 100000])
    def test_chunking_does_not_change_the_result(self, chunk: int) -> None:
        poses, times = random_walk(3000, seed=3)
        grid = Grid(GridConfig())
        reference = run(CellSampler(grid), poses, times)
        assert run(CellSampler(grid), poses, times, chunk=chunk) == reference

    def test_timestamps_must_not_go_back(self) -> None:
        sampler = CellSampler(GRID)
        sampler.push(poses_at([0.5]), [5.0])
        with pytest.raises(ValueError, match="non-decreasing"):
            sampler.push(poses_at([0.5]), [4.0])

    def test_ties_pick_the_first_frame(self) -> None:
        writes = run(CellSampler(GRID), poses_at([0.5, 0.5, 0.5]), np.arange(3.0))
        assert [w.frame for w in writes] == [0]


class TestRevisits:
    def test_a_cell_written_less_than_min_revisit_ago_is_not_rewritten(self) -> None:
        # cell 0 at t=0-1, cell 1 at t=2, back to cell 0 at t=3 (2 s after its write)
        sampler = CellSampler(GRID, min_revisit_s=10.0)
        writes = run(sampler, poses_at([0.5, 0.4, 1.5, 0.5]), np.array([0, 1, 2, 3.0]))
        assert [(w.key[0], w.frame) for w in writes] == [(0, 0), (1, 2)]
        assert sampler.stats.skipped_recent == 1

    def test_latest_replaces_on_a_late_revisit(self) -> None:
        sampler = CellSampler(GRID, min_revisit_s=10.0, policy="latest")
        writes = run(sampler, poses_at([0.5, 1.5, 0.2]), np.array([0, 1, 20.0]))
        assert [(w.key[0], w.frame, w.replaces) for w in writes] == [(0, 0, None), (1, 1, None),
                                                                     (0, 2, 0)]
        assert final_selection(writes)[writes[0].key].frame == 2

    def test_keep_best_keeps_the_better_centred_node(self) -> None:
        sampler = CellSampler(GRID, min_revisit_s=10.0, policy="keep-best")
        writes = run(sampler, poses_at([0.5, 1.5, 0.2, 1.5, 0.5]), np.array([0, 1, 20, 21, 40.0]))
        assert final_selection(writes)[writes[0].key].frame == 0
        assert sampler.stats.skipped_worse == 3  # x=0.2 is worse; equal scores keep the old node

    def test_keep_best_takes_a_better_later_visit(self) -> None:
        sampler = CellSampler(GRID, min_revisit_s=10.0, policy="keep-best")
        writes = run(sampler, poses_at([0.1, 1.5, 0.5]), np.array([0, 1, 20.0]))
        assert final_selection(writes)[writes[0].key].frame == 2

    def test_zero_min_revisit_rewrites_every_revisit(self) -> None:
        sampler = CellSampler(GRID, min_revisit_s=0.0)
        writes = run(sampler, poses_at([0.5, 1.5, 0.5, 1.5]), np.arange(4.0))
        assert len(writes) == 4 and sampler.stats.replaced == 2

    def test_bad_settings_are_refused(self) -> None:
        with pytest.raises(ValueError):
            CellSampler(GRID, policy="oldest")  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            CellSampler(GRID, min_revisit_s=-1)


class TestDeterminismAndScale:
    def test_same_input_same_writes(self) -> None:
        poses, times = random_walk(5000, seed=11)
        grid = Grid(GridConfig())
        assert run(CellSampler(grid), poses, times) == run(CellSampler(grid), poses, times)

    def test_nodes_are_far_fewer_than_frames_and_cells_unique(self) -> None:
        poses, times = random_walk(20000, seed=5)
        sampler = CellSampler(Grid(GridConfig()))
        final = final_selection(run(sampler, poses, times))
        assert 50 < len(final) < 20000 / 5
        assert sampler.stats.frames == 20000
        frames = [w.frame for w in final.values()]
        assert len(set(frames)) == len(frames)
