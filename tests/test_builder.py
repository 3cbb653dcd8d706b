"""The two-pass builder: nodes, encodings, edges, several sequences, merging."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from epg.data.memory import InMemorySequence
from epg.encoders.base import Encoder, l2_normalize
from epg.encoders.histogram import ColorHistogramEncoder
from epg.errors import MapFileError
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import Grid, GridConfig
from epg.geometry.trajectory import random_walk
from epg.graph.edges import build_edges
from epg.graph.epg import (
    EDGE_SPATIAL,
    EDGE_TRAVERSAL,
    HELD_OUT_BUNDLE,
    HELD_OUT_EMBEDDING,
    HELD_OUT_POSE,
    HELD_OUT_PREFIX,
)
from epg.mapping.builder import BuildConfig, SequenceInput, build_map, plan_nodes
from epg.mapping.heldout import HELD_OUT_BUNDLES, HELD_OUT_WIDTH, OnlineHeldOut, spread_runs
from epg.mapping.merge import merge_maps
from epg.mapping.sampler import CellSampler, final_selection

INTRINSICS = Intrinsics(50.0, 50.0, 32.0, 24.0, 64, 48)


def coloured_image(index: int) -> np.ndarray:
    """A small image whose colour encodes the frame index (so encodings are checkable)."""
    image = np.zeros((48, 64, 3), np.uint8)
    image[..., 0] = index % 256
    image[..., 1] = (index // 256) % 256
    image[:, :32, 2] = 200
    return image


def walk_sequence(n: int = 3000, seed: int = 0, name: str = "walk") -> InMemorySequence:
    poses, times = random_walk(n, seed=seed, bound=3.0)
    return InMemorySequence(poses, times, coloured_image, INTRINSICS, up=(0, 0, 1), name=name)


class CountingEncoder(Encoder):
    """Records which frames it saw; its embedding is the first pixel (frame id)."""

    name = "counting"
    modality = "localization"

    def __init__(self) -> None:
        self.seen: list[int] = []

    @property
    def dim(self) -> int:
        return 4

    def config(self) -> dict:
        return {}

    def encode(self, images: Sequence[np.ndarray]) -> np.ndarray:
        ids = [int(im[0, 0, 0]) + 256 * int(im[0, 0, 1]) for im in images]
        self.seen += ids
        return l2_normalize(np.array([[i + 1, 1, 0, 0] for i in ids], np.float32))


class FittedEncoder(CountingEncoder):
    """Exercises the vocabulary + map projection hooks."""

    name = "fitted"

    def __init__(self) -> None:
        super().__init__()
        self.prior: int | None = None
        self.mean: np.ndarray | None = None

    @property
    def needs_prior_fit(self) -> bool:
        return True

    @property
    def is_fitted(self) -> bool:
        return self.prior is not None and self.mean is not None

    def fit_prior(self, images: Sequence[np.ndarray]) -> None:
        self.prior = len(images)

    def fit_map(self, features: np.ndarray) -> np.ndarray:
        self.mean = features.mean(axis=0)
        return l2_normalize(features - self.mean)

    def state_dict(self) -> dict:
        return {"mean": self.mean}


class TestPlan:
    def test_plan_matches_the_sampler_final_selection(self) -> None:
        seq = walk_sequence()
        config = BuildConfig(grid=GridConfig(0.4, 30, 30))
        plan = plan_nodes([SequenceInput(seq)], config)
        table = seq.pose_table()
        sampler = CellSampler(Grid(config.grid), 10.0, "latest")
        writes = sampler.push(table.poses, table.timestamps) + sampler.close()
        expected = sorted(w.frame for w in final_selection(writes).values())
        assert plan.frame_index.tolist() == expected
        assert len(np.unique(plan.keys, axis=0)) == len(expected)

    def test_frames_range_restricts_the_plan(self) -> None:
        seq = walk_sequence()
        plan = plan_nodes([SequenceInput(seq, frames=slice(100, 600))], BuildConfig())
        assert plan.frame_index.min() >= 100 and plan.frame_index.max() < 600
        assert plan.stats.frames == 500


class TestBuild:
    def test_encoder_runs_once_per_node_in_time_order_then_on_the_held_out_frames(self) -> None:
        encoder = CountingEncoder()
        graph, report = build_map([SequenceInput(walk_sequence())], {"localization": encoder},
                                  BuildConfig(), batch_size=7, progress=False)
        n = len(graph)
        assert encoder.seen[:n] == graph.frame_index.tolist()
        assert len(encoder.seen) == n + graph.build["stats"]["frames_encoded_held_out"] == n + 40
        assert graph.build["stats"]["frames_encoded"] == len(graph) < 3000 / 5
        assert graph.build["stats"]["frames_seen"] == 3000
        assert np.all(np.diff(graph.timestamps) >= 0)
        assert report.encode_s["localization"] >= 0
        emb = graph.embeddings["localization"]
        assert emb.dtype == np.float16 and emb.shape == (len(graph), 4)
        np.testing.assert_allclose(np.linalg.norm(emb.astype(np.float32), axis=1), 1, atol=2e-3)

    def test_map_fitted_encoder_gets_prior_and_projection(self) -> None:
        encoder = FittedEncoder()
        config = BuildConfig(prior_fit_frames=10)
        graph, _ = build_map([SequenceInput(walk_sequence())], {"localization": encoder},
                             config, progress=False)
        assert encoder.prior == 10
        assert graph.build["stats"]["prior_fit_frames"] == 10
        assert set(graph.encoder_state["localization"]) == {"mean"}

    def test_no_encoders_gives_a_pose_only_map(self) -> None:
        graph, _ = build_map([SequenceInput(walk_sequence(500))], {}, progress=False)
        assert len(graph) > 0 and graph.embeddings == {}
        assert graph.build["stats"]["frames_encoded"] == 0

    def test_wrong_modality_is_refused(self) -> None:
        with pytest.raises(ValueError, match="localization encoder, not semantic"):
            build_map([SequenceInput(walk_sequence(100))], {"semantic": CountingEncoder()},
                      progress=False)

    def test_deterministic(self) -> None:
        def once():
            return build_map([SequenceInput(walk_sequence())],
                             {"localization": ColorHistogramEncoder()}, progress=False)[0]
        a, b = once(), once()
        np.testing.assert_array_equal(a.poses, b.poses)
        np.testing.assert_array_equal(a.embeddings["localization"], b.embeddings["localization"])
        np.testing.assert_array_equal(a.edges, b.edges)

    def test_bad_poses_are_skipped_and_counted(self) -> None:
        poses, times = random_walk(400, seed=2)
        poses[10] = np.nan
        poses[20, :3, :3] *= 2
        seq = InMemorySequence(poses, times, coloured_image, INTRINSICS, up=(0, 0, 1))
        assert [s.index for s in seq.skipped] == [10, 20]
        graph, _ = build_map([SequenceInput(seq)], {}, progress=False)
        assert 10 not in graph.frame_index and 20 not in graph.frame_index
        assert graph.build["stats"]["frames_with_pose"] == 398


class TestEdges:
    def test_traversal_edges_chain_each_sequence_and_spatial_edges_touch(self) -> None:
        graph, _ = build_map([SequenceInput(walk_sequence())], {}, progress=False)
        trav = graph.edges[graph.edge_kind == EDGE_TRAVERSAL]
        assert len(trav) == len(graph) - 1
        spatial = graph.edges[graph.edge_kind == EDGE_SPATIAL]
        assert len(spatial) > 0
        cells = graph.keys[:, :3]
        assert np.abs(cells[spatial[:, 0]] - cells[spatial[:, 1]]).max() <= 1
        d = graph.directions
        cos = np.einsum("ij,ij->i", d[spatial[:, 0]], d[spatial[:, 1]])
        assert cos.min() >= np.cos(np.radians(60)) - 1e-6
        # a traversal edge is at least as long as the straight line between its nodes
        straight = np.linalg.norm(graph.positions[trav[:, 0]] - graph.positions[trav[:, 1]], axis=1)
        assert np.all(graph.edge_length[graph.edge_kind == EDGE_TRAVERSAL] >= straight - 1e-4)

    def test_duplicate_pairs_keep_the_traversal_kind(self) -> None:
        keys = np.array([[0, 0, 0, 0, 0], [0, 0, 0, 0, 1]])
        pos = np.zeros((2, 3))
        d = np.array([[1.0, 0, 0], [1.0, 0, 0]])
        idx, kind, _ = build_edges(np.zeros(2, int), np.arange(2.0), np.arange(2.0), keys, pos, d, 60)
        assert idx.tolist() == [[0, 1]] and kind.tolist() == [EDGE_TRAVERSAL]


class TestSeveralSequences:
    def test_offsets_separate_sequences_and_each_is_chained(self) -> None:
        a, b = walk_sequence(1500, 0, "a"), walk_sequence(1500, 1, "b")
        graph, _ = build_map([SequenceInput(a, "a"), SequenceInput(b, "b", offset=(100, 0, 0))],
                             {}, progress=False)
        assert [s["name"] for s in graph.sequences] == ["a", "b"]
        in_b = graph.sequence == 1
        assert graph.positions[in_b, 0].min() > 90 and graph.positions[~in_b, 0].max() < 10
        trav = graph.edges[graph.edge_kind == EDGE_TRAVERSAL]
        assert np.all(graph.sequence[trav[:, 0]] == graph.sequence[trav[:, 1]])
        assert len(trav) == len(graph) - 2

    def test_a_shared_world_follows_the_newest_sequence(self) -> None:
        a = walk_sequence(1500, 0, "a")
        graph, _ = build_map([SequenceInput(a, "first"), SequenceInput(a, "second")], {},
                             progress=False)
        assert np.all(graph.sequence == 1)


class TestHeldOut:
    def test_frames_between_nodes_are_encoded_with_their_poses(self) -> None:
        sequence = walk_sequence(1500)
        graph, _ = build_map([SequenceInput(sequence)], {"localization": ColorHistogramEncoder()},
                             progress=False)
        emb, poses, runs = (graph.extras[n] for n in (HELD_OUT_EMBEDDING, HELD_OUT_POSE, HELD_OUT_BUNDLE))
        assert len(np.unique(runs)) == HELD_OUT_BUNDLES and len(emb) == HELD_OUT_BUNDLES * HELD_OUT_WIDTH
        assert emb.dtype == np.float16 and emb.shape[1] == graph.embeddings["localization"].shape[1]
        assert graph.build["stats"]["frames_encoded_held_out"] == len(emb)
        table = sequence.pose_table()
        held = [i for i in range(len(table)) if any(np.array_equal(table.poses[i], p) for p in poses)]
        assert len(held) == len(emb) and not set(held) & set(graph.frame_index.tolist())
        images = [sequence.frame(int(table.indices[i])).image() for i in held]
        np.testing.assert_allclose(emb, ColorHistogramEncoder().encode(images), atol=1e-3)

    def test_no_localization_encoder_or_too_few_nodes_holds_nothing_out(self) -> None:
        graph, _ = build_map([SequenceInput(walk_sequence(1500))], {}, progress=False)
        assert not any(k.startswith(HELD_OUT_PREFIX) for k in graph.extras)
        short, _ = build_map([SequenceInput(walk_sequence(30))], {"localization": ColorHistogramEncoder()},
                             progress=False)
        assert len(short) <= HELD_OUT_WIDTH or HELD_OUT_BUNDLE in short.extras
        assert short.build["stats"]["frames_encoded_held_out"] == len(short.extras.get(HELD_OUT_BUNDLE, []))

    def test_a_merge_keeps_both_maps_held_out_frames(self) -> None:
        a, b = TestMerge().build(0), TestMerge().build(1)
        merged = merge_maps(a, b, offset_b=(50, 0, 0))
        runs = merged.extras[HELD_OUT_BUNDLE]
        assert len(np.unique(runs)) == len(np.unique(a.extras[HELD_OUT_BUNDLE])) * 2
        n = len(a.extras[HELD_OUT_BUNDLE])
        moved = merged.extras[HELD_OUT_POSE][n:, 0, 3]
        np.testing.assert_allclose(moved, b.extras[HELD_OUT_POSE][:, 0, 3] + 50)


class TestOnlineHeldOut:
    """The live build's held-out rule: the frame halfway between consecutive node writes."""

    def test_the_middle_frame_of_each_gap(self) -> None:
        picker: OnlineHeldOut[str] = OnlineHeldOut()
        for i in range(30):
            picker.seen(i, f"f{i}")
            if i == 4:
                assert picker.written(2) is None  # the first node: no gap before it
            if i == 20:
                assert picker.written(12) == (7, "f7")
            if i == 29:
                assert picker.written(13) is None  # neighbours: no frame between them
        assert min(picker.recent) == 13

    def test_memory_is_bounded_by_count_and_bytes(self) -> None:
        picker: OnlineHeldOut[int] = OnlineHeldOut(limit=10, limit_bytes=1000)
        for i in range(100):
            picker.seen(i, i, size=300)
        assert len(picker.recent) == 3 and picker.recent_bytes == 900
        assert picker.written(0) is None and picker.written(99) is None  # frame 49 was dropped
        picker = OnlineHeldOut(limit=10)
        for i in range(100):
            picker.seen(i, i)
        assert len(picker.recent) == 10

    def test_spread_runs_keeps_the_ends(self) -> None:
        assert spread_runs(list(range(20)), 4) == [0, 6, 12, 19]
        assert spread_runs([1, 2], 8) == [1, 2] and spread_runs([], 8) == []


class TestMerge:
    def build(self, seed: int, encoder: Encoder | None = None):
        encoders = {"localization": encoder or ColorHistogramEncoder()}
        return build_map([SequenceInput(walk_sequence(1500, seed), f"s{seed}")], encoders,
                         progress=False)[0]

    def test_merge_with_offset_keeps_all_nodes(self) -> None:
        a, b = self.build(0), self.build(1)
        merged = merge_maps(a, b, offset_b=(50, 0, 0))
        assert len(merged) == len(a) + len(b)
        assert len(merged.sequences) == 2 and merged.sequences[1]["offset"] == [50, 0, 0]
        np.testing.assert_array_equal(merged.embeddings["localization"][: len(a)],
                                      a.embeddings["localization"])
        trav = merged.edge_kind == EDGE_TRAVERSAL
        assert trav.sum() == len(a) - 1 + len(b) - 1

    def test_shared_cells_resolve_by_policy(self) -> None:
        a, b = self.build(0), self.build(1)
        latest = merge_maps(a, b)
        shared = len(a) + len(b) - len(latest)
        assert shared > 0
        assert len(np.unique(latest.keys, axis=0)) == len(latest)
        best = merge_maps(a, b, policy="keep-best")
        assert len(best) == len(latest)
        assert best.scores.sum() >= latest.scores.sum()

    def test_incompatible_encoders_are_refused(self) -> None:
        a = self.build(0)
        b = self.build(1, ColorHistogramEncoder(bins=(4, 4, 4)))
        with pytest.raises(MapFileError, match="encoders differ"):
            merge_maps(a, b)

    def test_separately_fitted_state_is_refused(self) -> None:
        a = build_map([SequenceInput(walk_sequence(800, 0))], {"localization": FittedEncoder()},
                      progress=False)[0]
        b = build_map([SequenceInput(walk_sequence(800, 1))], {"localization": FittedEncoder()},
                      progress=False)[0]
        with pytest.raises(MapFileError, match="fitted separately"):
            merge_maps(a, b)


class TestOnline:
    def test_live_build_gives_the_offline_map(self) -> None:
        from epg.mapping.online import OnlineBuilder

        seq = walk_sequence(2500, seed=4)
        offline, _ = build_map([SequenceInput(seq)], {"localization": ColorHistogramEncoder()},
                               progress=False)
        live = OnlineBuilder({"localization": ColorHistogramEncoder()}, batch_size=5)
        for frame in seq.frames():
            live.add(frame)
            assert len(live.frames) <= 7  # only the open visit's best and queued frames stay
        graph = live.finish()
        np.testing.assert_array_equal(graph.frame_index, offline.frame_index)
        np.testing.assert_array_equal(graph.keys, offline.keys)
        np.testing.assert_array_equal(graph.embeddings["localization"], offline.embeddings["localization"])
        np.testing.assert_array_equal(graph.edges, offline.edges)
        stats = graph.build["stats"]
        assert stats["frames_encoded"] == stats["writes"] >= len(graph)

    def test_a_vocabulary_is_needed_up_front(self) -> None:
        from epg.errors import EncoderError
        from epg.mapping.online import OnlineBuilder

        with pytest.raises(EncoderError, match="needs its vocabulary"):
            OnlineBuilder({"localization": FittedEncoder()})
