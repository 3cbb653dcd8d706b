"""A live map's held-out frames do not depend on how fast its frames arrive: the same frames
streamed as fast as accepted (batches of 16, the encoders behind) or at their recorded rate
(one by one, the clock moving with the stamps, the encoders keeping up) give the same
held-out frames and thresholds as `epg build` (docs/design.md section 25)."""

from __future__ import annotations

import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import dataset_path
from test_builder import INTRINSICS, walk_sequence

import epg.tasks.live as live_module
from epg.data.detect import detect_format, open_sequence
from epg.data.frame import PosedSequence
from epg.encoders.histogram import ColorHistogramEncoder
from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_EMBEDDING, HELD_OUT_POSE, EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping.builder import SequenceInput, build_map
from epg.tasks.live import LiveBusyError, LiveFrame, create_live_map
from epg.tasks.verdict import calibrate_and_store

FAST_BATCH = 16
"""Frames per request at --rate 0 (`epg.serve.client.MAX_BATCH`)."""


class RecordedClock:
    """`time` for epg.tasks.live whose monotonic clock is the stream's: at the recorded rate a
    frame arrives when its stamp says."""

    def __init__(self) -> None:
        self.now = 0.0
        self.perf_counter = time.perf_counter
        self.sleep = time.sleep

    def monotonic(self) -> float:
        return self.now


def live_frames(sequence: PosedSequence, frames: slice | None) -> Iterator[LiveFrame]:
    table = sequence.pose_table().select(frames)
    for i in table.indices.tolist():
        frame = sequence.frame(int(i))
        on_disk = frame.image_path.suffix == ".jpg" and frame.image_path.is_file()
        colour = frame.image_path.read_bytes() if on_disk else frame.image()
        yield LiveFrame(colour, frame.pose, frame.timestamp, intrinsics=frame.intrinsics or INTRINSICS)


def stream(folder: Path, sequence: PosedSequence, frames: slice | None, recorded_rate: bool,
           monkeypatch: pytest.MonkeyPatch, localization: str = "color-histogram",
           vocab: Path | None = None) -> EmbeddingPoseGraph:
    """The compacted live map of `frames`, streamed at the recorded rate or as fast as accepted."""
    clock = RecordedClock()
    if recorded_rate:
        monkeypatch.setattr(live_module, "time", types.SimpleNamespace(
            monotonic=clock.monotonic, perf_counter=clock.perf_counter, sleep=clock.sleep,
            time=clock.monotonic))
    up = None if sequence.up is None else sequence.up.tolist()
    live = create_live_map(folder, "map", semantic="none", localization=localization, up=up,
                           fsync="none", vocab=vocab)
    items = list(live_frames(sequence, frames))
    if recorded_rate:
        for item in items:
            clock.now = item.stamp - items[0].stamp
            live.add_many([item])
            assert live.wait_encoded(30.0)
    else:
        sent = 0
        while sent < len(items):
            try:
                sent += len(live.add_many(items[sent:sent + FAST_BATCH]))
            except LiveBusyError:
                time.sleep(0.01)
    live.close()
    monkeypatch.undo()
    return load_map(folder / "map.epg", verify=True)


def offline(sequence: PosedSequence, frames: slice | None) -> EmbeddingPoseGraph:
    graph, _ = build_map([SequenceInput(sequence, frames=frames)], {"localization": ColorHistogramEncoder()},
                         progress=False)
    calibrate_and_store(graph)
    return graph


def held_out(graph: EmbeddingPoseGraph) -> dict[str, Any]:
    keys = (HELD_OUT_POSE, HELD_OUT_EMBEDDING, HELD_OUT_BUNDLE)
    return {key: np.asarray(graph.extras[key]) for key in keys}


def assert_same_held_out(a: EmbeddingPoseGraph, b: EmbeddingPoseGraph) -> None:
    mine, theirs = held_out(a), held_out(b)
    np.testing.assert_allclose(mine[HELD_OUT_POSE], theirs[HELD_OUT_POSE], atol=1e-6)
    np.testing.assert_array_equal(mine[HELD_OUT_EMBEDDING], theirs[HELD_OUT_EMBEDDING])
    np.testing.assert_array_equal(mine[HELD_OUT_BUNDLE], theirs[HELD_OUT_BUNDLE])
    for key in ("simple", "bundle"):
        assert a.build["verdict"][key] == pytest.approx(b.build["verdict"][key])


def assert_two_rates_match_the_build(tmp_path: Path, sequence: PosedSequence, frames: slice | None,
                                     monkeypatch: pytest.MonkeyPatch) -> EmbeddingPoseGraph:
    (tmp_path / "fast").mkdir()
    (tmp_path / "recorded").mkdir()
    fast = stream(tmp_path / "fast", sequence, frames, False, monkeypatch)
    recorded = stream(tmp_path / "recorded", sequence, frames, True, monkeypatch)
    built = offline(sequence, frames)
    np.testing.assert_array_equal(fast.keys, built.keys)
    np.testing.assert_array_equal(recorded.keys, built.keys)
    assert_same_held_out(fast, built)
    assert_same_held_out(recorded, built)
    return built


class TestHeldOutAtTwoRates:
    def test_a_generated_walk(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        built = assert_two_rates_match_the_build(tmp_path, walk_sequence(400, seed=4), None, monkeypatch)
        assert len(built.extras[HELD_OUT_BUNDLE]) >= 10

    def test_the_last_visit_picks_its_held_out_frame(self, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
        """RedKitchen 0:300: 12 nodes, 10 held-out frames offline; a live map lost the gap
        before its last node (flushed when the session drains) and kept 5."""
        data = dataset_path("7scenes-redkitchen")
        sequence = open_sequence(data, detect_format(data))
        built = assert_two_rates_match_the_build(tmp_path, sequence, slice(0, 300), monkeypatch)
        assert len(built) == 12 and len(built.extras[HELD_OUT_BUNDLE]) == 10


@pytest.mark.realdata
def test_a_vlad_live_map_has_the_builds_bits(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """effnet-vlad (its PCA from the vocabulary file), RedKitchen 0:600 at the recorded rate
    (the worker encodes one node at a time, the build 16): node and held-out embeddings are
    bit-identical to the build's. Before the PCA projection went float64, 1 of the 780 node
    elements was one fp16 step off (issue 37)."""
    from epg.encoders.base import create_encoder
    from epg.encoders.vlad import VladPcaEncoder
    from epg.mapping import vocab

    data = dataset_path("7scenes-redkitchen")
    sequence = open_sequence(data, detect_format(data))
    path = tmp_path / "vocab.safetensors"
    vocab.main([data], path, images=40)  # as `epg fit-vocab ../shared/data/7scenes-redkitchen --images 40`
    live = stream(tmp_path, sequence, slice(0, 600), True, monkeypatch, "effnet-vlad", path)  # batches of 1
    encoder = create_encoder("effnet-vlad")
    assert isinstance(encoder, VladPcaEncoder)
    encoder.load_vocabulary(path)
    built, _ = build_map([SequenceInput(sequence, frames=slice(0, 600))], {"localization": encoder},
                         progress=False)
    np.testing.assert_array_equal(live.keys, built.keys)
    np.testing.assert_array_equal(live.embeddings["localization"], built.embeddings["localization"])
    np.testing.assert_array_equal(held_out(live)[HELD_OUT_EMBEDDING], held_out(built)[HELD_OUT_EMBEDDING])
