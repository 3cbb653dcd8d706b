"""Live maps: the journal, the ingest object, compaction (docs/design.md section 25)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from boxroom import CAMERA, room_points, room_sequence
from scipy.spatial import cKDTree
from test_builder import INTRINSICS, walk_sequence

from epg.encoders.histogram import ColorHistogramEncoder
from epg.errors import EncoderError, EpgError
from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_EMBEDDING, HELD_OUT_POSE
from epg.graph.scene import graph_scene_cloud
from epg.graph.storage import load_map
from epg.io.journal import Journal, scan
from epg.mapping.builder import BuildConfig, SequenceInput, build_map
from epg.mapping.revisit import CHANGED, CONFIRMATIONS, FIRST_SEEN, changes_since, node_life
from epg.tasks.live import (
    LiveBusyError,
    LiveMap,
    create_live_map,
    live_paths,
    node_depth_path,
    pose_from_position_quaternion,
)
from epg.tasks.verdict import calibrate_and_store


def feed(live: LiveMap, frames: list, start: int = 0) -> list:
    return [live.add(f.image(), f.pose, f.timestamp, intrinsics=INTRINSICS) for f in frames[start:]]


def assert_offline_equal(path: Path, frames: int, seed: int, held_out: bool = True) -> None:
    """The live map at `path` is the offline build of the walk: nodes, embeddings, edges and
    (`held_out`, without a restart, which loses the frames a held-out frame is picked from) the
    held-out frames and the thresholds calibrated on them."""
    graph = load_map(path, verify=True)
    offline, _ = build_map([SequenceInput(walk_sequence(frames, seed))],
                           {"localization": ColorHistogramEncoder()}, BuildConfig(), progress=False)
    np.testing.assert_array_equal(graph.keys, offline.keys)
    np.testing.assert_allclose(graph.poses, offline.poses, atol=1e-6)
    np.testing.assert_array_equal(graph.embeddings["localization"], offline.embeddings["localization"])
    np.testing.assert_array_equal(graph.edges, offline.edges)
    if held_out:
        for key in (HELD_OUT_POSE, HELD_OUT_EMBEDDING, HELD_OUT_BUNDLE):
            np.testing.assert_allclose(np.asarray(graph.extras[key], np.float64),
                                       np.asarray(offline.extras[key], np.float64), atol=1e-6)
        calibrate_and_store(offline)
        assert graph.build["verdict"]["source"] == "held-out"
        for key in ("simple", "bundle"):
            assert graph.build["verdict"][key] == pytest.approx(offline.build["verdict"][key])


class TestJournal:
    def test_records_round_trip_and_a_torn_tail_is_dropped(self, tmp_path: Path) -> None:
        path = tmp_path / "j.journal"
        journal = Journal(path)
        at = journal.append(2, {"seq": 0}, b"pixels")
        journal.append(2, {"seq": 1}, b"more")
        journal.sync()
        assert journal.read(at, 6) == b"pixels"
        journal.close()
        whole = path.read_bytes()
        path.write_bytes(whole[:-3])
        records, end, problem = scan(path)
        assert [r.meta["seq"] for r in records] == [0] and problem and "short record" in problem
        assert end == records[0].end

    def test_a_wrong_checksum_ends_the_journal(self, tmp_path: Path) -> None:
        path = tmp_path / "j.journal"
        journal = Journal(path)
        journal.append(2, {"seq": 0}, b"abc")
        journal.close()
        data = bytearray(path.read_bytes())
        data[-1] ^= 0xFF
        path.write_bytes(bytes(data))
        assert scan(path)[0] == [] and "checksum" in (scan(path)[2] or "")

    def test_bad_policy(self, tmp_path: Path) -> None:
        with pytest.raises(EpgError, match="fsync policy"):
            Journal(tmp_path / "j", fsync="sometimes")  # type: ignore[arg-type]


class TestLiveMap:
    def test_compacted_map_is_the_offline_build(self, tmp_path: Path) -> None:
        frames = list(walk_sequence(400, seed=4).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        acks = feed(live, frames)
        assert [a.seq for a in acks] == list(range(400))
        assert {a.action for a in acks} <= {"new_cell", "visit_extended", "revisit", "revisit_ignored"}
        assert acks[0].action == "new_cell" and acks[0].kept
        assert live.wait_encoded()
        snapshot = live.search()
        graph = snapshot.graph
        assert len(graph) > 10 and graph.embeddings["localization"].shape[0] == len(graph)
        assert live.status()["queue_depth"] == 0
        live.close()
        assert not live_paths(tmp_path / "walk.epg")[1].exists()
        assert_offline_equal(tmp_path / "walk.epg", 400, 4)
        graph = load_map(tmp_path / "walk.epg")
        assert "reloc_profile" in graph.build and "verdict" in graph.build
        assert graph.image_path(0).is_file()

    def test_a_crash_is_replayed_and_a_torn_record_dropped(self, tmp_path: Path) -> None:
        frames = list(walk_sequence(300, seed=5).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram")
        feed(live, frames[:180])
        durable = live.durable_seq
        live._stop = True  # a crash: nothing folded, the lock let go by the dying process
        live._release_lock()
        journal = live_paths(tmp_path / "walk.epg")[1]
        with open(journal, "ab") as f:
            f.write(b"EPGJ\x02\x10\x00")
        messages: list[str] = []
        again = LiveMap(tmp_path / "walk.epg", log=messages.append)
        assert any("torn" in m for m in messages) and durable + 1 <= again.seq <= 180
        feed(again, frames, again.seq)
        again.close()
        assert_offline_equal(tmp_path / "walk.epg", 300, 5, held_out=False)

    def test_continuing_after_compaction_starts_a_sequence(self, tmp_path: Path) -> None:
        frames = list(walk_sequence(200, seed=6).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        feed(live, frames[:100])
        live.compact()
        first = len(load_map(tmp_path / "walk.epg"))
        later = [f.__class__(**{**f.__dict__, "timestamp": f.timestamp + 100}) for f in frames[100:]]
        feed(live, later)
        live.close()
        graph = load_map(tmp_path / "walk.epg", verify=True)
        assert set(graph.sequence.tolist()) == {0, 1} and len(graph) >= first
        runs = np.unique(graph.extras[HELD_OUT_BUNDLE])
        assert len(runs) == 4 and len(graph.extras[HELD_OUT_POSE]) == 20  # 1 from the first session

    def test_revisits_keep_each_cells_life_record(self, tmp_path: Path) -> None:
        """A later session through the same cells: where the view changed (half the place,
        its colours inverted) the node records the change, elsewhere one more confirmation;
        `changes_since` lists exactly the changed cells."""
        frames = list(walk_sequence(300, seed=9).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        feed(live, frames)
        live.compact()
        split = float(np.median(load_map(tmp_path / "walk.epg").positions[:, 0]))
        for f in frames:
            image = f.image()
            live.add(255 - image if f.pose[0, 3] > split else image, f.pose, f.timestamp + 1000,
                     intrinsics=INTRINSICS)
        live.close()
        graph = load_map(tmp_path / "walk.epg", verify=True)
        life = node_life(graph)
        second = graph.sequence == 1
        assert second.sum() > 10 and np.all(life[FIRST_SEEN][second] < 1000)
        inverted = second & (graph.positions[:, 0] > split)
        assert inverted.any() and np.all(life[CHANGED][inverted] >= 1000)
        kept = second & ~inverted
        assert kept.any() and np.all(life[CONFIRMATIONS][kept] >= 1) and np.all(life[CHANGED][kept] < 0)
        listed = {c["node"] for c in changes_since(graph, 1000.0) if c["change"] == "changed"}
        assert listed == set(np.flatnonzero(inverted).tolist())

    def test_the_encoders_are_warmed_before_the_first_frame(self, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
        """Opening a live map runs its encoders once (their sessions and tables load then, not
        on the first nodes); a warm-up that fails is said and the map still opens."""
        seen: list[tuple[int, ...]] = []
        encode = ColorHistogramEncoder.encode

        def counted(self: ColorHistogramEncoder, images: list) -> np.ndarray:
            seen.append(tuple(np.asarray(images[0]).shape))
            return encode(self, images)

        monkeypatch.setattr(ColorHistogramEncoder, "encode", counted)
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        assert seen == [(480, 640, 3)] and live.seq == 0
        live.close(compact=False)

        def broken(self: ColorHistogramEncoder, images: list) -> np.ndarray:
            raise RuntimeError("no session")

        monkeypatch.setattr(ColorHistogramEncoder, "encode", broken)
        said: list[str] = []
        live = LiveMap(tmp_path / "walk.epg", log=said.append)
        assert any("warming the encoders failed (no session)" in m for m in said)
        live.close(compact=False)

    def test_a_live_map_fuses_its_nodes_depth_into_a_scene_cloud(self, tmp_path: Path) -> None:
        """With scene_cloud, each compaction fuses every node's depth (kept beside its image in
        NAME.frames/) into the map's cloud, on the walls the camera saw; without, none."""
        sequence = room_sequence(40)
        for name, voxel in (("room", 0.05), ("plain", None)):
            live = create_live_map(tmp_path, name, semantic="none", localization="color-histogram",
                                   fsync="none", scene_cloud=voxel)
            for i in range(20):
                f = sequence.frame(i)
                live.add(f.image(), f.pose, f.timestamp, intrinsics=CAMERA, depth=f.depth())
            live.compact()
            for i in range(20, 40):
                f = sequence.frame(i)
                live.add(f.image(), f.pose, f.timestamp + 100, intrinsics=CAMERA, depth=f.depth())
            live.close()
        graph = load_map(tmp_path / "room.epg", verify=True)
        cloud = graph_scene_cloud(graph)
        assert cloud is not None and cloud.voxel == pytest.approx(0.05) and len(cloud.points) > 1000
        assert set(graph.sequence.tolist()) == {0, 1} and graph.build["live"]["scene_cloud"] == 0.05
        distance, _ = cKDTree(room_points(0.01)).query(cloud.points)
        assert np.quantile(distance, 0.95) < 0.05
        assert all(node_depth_path(graph.image_path(n)).is_file() for n in range(len(graph)))
        plain = load_map(tmp_path / "plain.epg", verify=True)
        assert graph_scene_cloud(plain) is None and "scene_cloud" not in plain.build["live"]
        with pytest.raises(EpgError, match="scene_cloud"):
            create_live_map(tmp_path, "bad", semantic="none", localization="color-histogram", scene_cloud=0.0)

    def test_a_full_queue_says_busy(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        frames = list(walk_sequence(300, seed=7).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               queue_limit=1, fsync="none")
        encode = live.builder.encode

        def slow_encode(batch: list) -> dict:
            time.sleep(0.5)
            return encode(batch)

        monkeypatch.setattr(live.builder, "encode", slow_encode)
        with pytest.raises(LiveBusyError) as busy:
            feed(live, frames)
        assert busy.value.retry_after_s > 0
        live.close()

    def test_bad_frames_and_names(self, tmp_path: Path) -> None:
        with pytest.raises(EpgError, match="not a map name"):
            create_live_map(tmp_path, "../x", semantic="none", localization="color-histogram")
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram")
        image = np.zeros((48, 64, 3), np.uint8)
        with pytest.raises(EpgError, match="intrinsics"):
            live.add(image, np.eye(4), 0.0)
        with pytest.raises(EpgError, match="rigid"):
            live.add(image, np.full((4, 4), 2.0), 0.0, intrinsics=INTRINSICS)
        with pytest.raises(EpgError, match="camera is 64x48"):
            live.add(np.zeros((10, 10, 3), np.uint8), np.eye(4), 0.0, intrinsics=INTRINSICS)
        with pytest.raises(EpgError, match="open in another process"):
            LiveMap(tmp_path / "walk.epg")
        live.close()
        pose = pose_from_position_quaternion([1, 2, 3], [0, 0, 0, 1])
        np.testing.assert_allclose(pose[:3, 3], [1, 2, 3])

    def test_a_vlad_encoder_needs_its_vocabulary(self, tmp_path: Path) -> None:
        with pytest.raises(EncoderError, match="vocabulary"):
            create_live_map(tmp_path, "walk", semantic="none", localization="rootsift-vlad")
