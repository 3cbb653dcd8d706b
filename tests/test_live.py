"""Live maps: the journal, the ingest object, compaction (docs/design.md section 25)."""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from boxroom import CAMERA, room_points, room_sequence
from hardening import crashed_live_map, flip_byte, frame_records, register_word_encoder
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from test_builder import INTRINSICS, walk_sequence

from epg.encoders.histogram import ColorHistogramEncoder
from epg.errors import EncoderError, EpgError
from epg.geometry.camera import Intrinsics
from epg.graph.epg import HELD_OUT_BUNDLE, HELD_OUT_EMBEDDING, HELD_OUT_POSE
from epg.graph.scene import graph_scene_cloud
from epg.graph.storage import load_map, verify_map
from epg.io.journal import Journal, read_journal, scan
from epg.mapping.builder import BuildConfig, SequenceInput, build_map
from epg.mapping.revisit import CHANGED, CONFIRMATIONS, FIRST_SEEN, changes_since, node_life
from epg.tasks.live import (
    FRAME,
    LiveBusyError,
    LiveFrame,
    LiveMap,
    compact_live_map,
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


class TestHostileFrames:
    """Issue 35: a frame is checked whole before it is acknowledged, and a refused frame or
    batch changes nothing (the sampler included), so that memory always matches the journal."""

    def test_a_refused_frame_changes_nothing(self, tmp_path: Path) -> None:
        frames = list(walk_sequence(120, seed=8).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        feed(live, frames[:40])
        i = 40
        while live._would_keep(np.asarray(frames[i].pose)):  # a frame the sampler would not keep
            feed(live, frames[i:i + 1])
            i += 1
        sampler = live.builder.sampler
        state = (live.seq, sampler.last_time, sampler.open_best_frame, live.journal.size)
        with pytest.raises(EpgError, match=f"colour image of frame {i}"):
            live.add(b"\xff\xd8 not a jpeg", frames[i].pose, frames[i].timestamp)
        with pytest.raises(EpgError, match=f"depth of frame {i}"):
            live.add(frames[i].image(), frames[i].pose, frames[i].timestamp, depth=b"junk")
        assert (live.seq, sampler.last_time, sampler.open_best_frame, live.journal.size) == state
        feed(live, frames, i)
        live.close()
        assert_offline_equal(tmp_path / "walk.epg", 120, 8)

    def test_a_batch_is_all_or_nothing(self, tmp_path: Path) -> None:
        frames = list(walk_sequence(80, seed=9).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        feed(live, frames[:30])
        batch = [LiveFrame(f.image(), f.pose, f.timestamp, intrinsics=INTRINSICS) for f in frames[30:50]]
        before = (live.seq, live.journal.size, live.builder.sampler.last_time)
        for bad in (replace(batch[10], pose=np.full((4, 4), 2.0)), replace(batch[10], pose=[[1, 0], [0]]),
                    replace(batch[10], stamp=batch[9].stamp - 1.0), replace(batch[10], colour=b"")):
            with pytest.raises(EpgError, match="frame 40"):
                live.add_many(batch[:10] + [bad] + batch[11:])
            assert (live.seq, live.journal.size, live.builder.sampler.last_time) == before
        acks = live.add_many(batch)
        assert [a.seq for a in acks] == list(range(30, 50))
        feed(live, frames, 50)
        live.close()
        assert_offline_equal(tmp_path / "walk.epg", 80, 9, held_out=False)

    def test_hostile_values_do_not_lock_the_session(self, tmp_path: Path) -> None:
        frames = list(walk_sequence(60, seed=10).frames())
        live = create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram",
                               fsync="none")
        first = frames[0]
        image, pose, stamp = first.image(), first.pose, first.timestamp
        for camera in (Intrinsics(1e9, 1e9, 32, 24, 64, 48), Intrinsics(1e-3, 1e-3, 32, 24, 64, 48)):
            with pytest.raises(EpgError, match="implausible"):
                live.add(image, pose, stamp, intrinsics=camera)
        for hostile in (1e308, -1.0, math.nan, math.inf, "0"):
            with pytest.raises(EpgError, match="stamp"):
                live.add(image, pose, hostile, intrinsics=INTRINSICS)  # type: ignore[arg-type]
        with pytest.raises(EpgError, match="depth is 4x4"):
            live.add(image, pose, stamp, intrinsics=INTRINSICS, depth=np.ones((4, 4), np.float32))
        with pytest.raises(EpgError, match="depth_scale"):
            live.add(image, pose, stamp, intrinsics=INTRINSICS, depth=np.ones((48, 64)), depth_scale=0.0)
        with pytest.raises(EpgError, match="non-finite"):
            live.add(image, np.full((4, 4), np.nan), stamp, intrinsics=INTRINSICS)
        assert live.seq == 0 and live.intrinsics is None and live.journal.size < 200
        feed(live, frames)
        live.close()
        assert_offline_equal(tmp_path / "walk.epg", 60, 10, held_out=False)


class TestEmptyLiveMap:
    def test_queries_on_a_map_without_nodes_answer_not_found(self, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
        """Issue 35: a new live map's first seconds (no node yet) answer through the typed
        answers: not found, no route, verdict unknown; never an exception."""
        from epg.data.frame import Frame
        from epg.tasks.disambiguate import disambiguate
        from epg.tasks.locate import locate_bundle, locate_image
        from epg.tasks.navigate import navigate
        from epg.tasks.query import NO_NODES

        register_word_encoder(monkeypatch)
        live = create_live_map(tmp_path, "m", semantic="words", localization="color-histogram", fsync="none")
        search = live.search()
        assert len(search.graph) == 0
        answer = search.answer("a cat", 5)
        assert not answer.found and answer.hits == []
        asked = disambiguate(search, "cat", k=5).to_json()
        assert asked["found"] is False and asked["groups"] == []
        for anyway in (False, True):
            route = navigate(search, "cat", [0, 0, 0], 0.0, anyway=anyway).to_json()
            assert route["found"] is False and route["waypoints"] == [] and route["warning"] == NO_NODES
        image = np.zeros((48, 64, 3), np.uint8)
        bundle = [Frame(i, "q", float(i), np.eye(4), INTRINSICS, Path("q"), image_loader=lambda: image)
                  for i in range(3)]
        for location in (locate_image(search, image), locate_bundle(search, bundle)):
            out = location.to_json()
            assert out["verdict"] == "unknown" and out["known"] is False and out["node"] == -1
            assert out["verdict_reason"] == NO_NODES and out["known_rule"] and "pose" not in out
        live.close()


class TestDamagedJournal:
    """Issue 35: a damaged record in the middle of a journal costs that record only; the damaged
    journal is kept aside, never deleted; the session record damaged is a clean error."""

    def test_a_flipped_byte_costs_its_record_only(self, tmp_path: Path) -> None:
        path = crashed_live_map(tmp_path / "a", 90, seed=3)
        journal = live_paths(path)[1]
        shutil.copytree(tmp_path / "a", tmp_path / "b")
        clean = LiveMap(tmp_path / "b" / "walk.epg")
        clean_frames = frame_records(live_paths(tmp_path / "b" / "walk.epg")[1])
        clean.close(compact=False)
        hit = [r for r in read_journal(journal).records if r.kind == FRAME][45]
        damaged = flip_byte(journal, hit.start + 20)
        messages: list[str] = []
        assert compact_live_map(path, log=messages.append)
        assert any("skipped a record with a wrong checksum" in m for m in messages), messages
        aside = [p for p in path.parent.iterdir() if ".journal.damaged-" in p.name]
        assert len(aside) == 1 and aside[0].read_bytes() == damaged
        folded = load_map(path, verify=True).build["live"]["frames"]
        assert folded == clean.seq  # the later frames are all there (before: 45 of 90)
        lost = set(clean_frames) - set(range(folded)) | {hit.meta["seq"]}
        assert len(lost) <= 3, lost

    def test_a_damaged_session_record_is_refused_and_kept(self, tmp_path: Path) -> None:
        path = crashed_live_map(tmp_path, 30, seed=4)
        journal = live_paths(path)[1]
        damaged = flip_byte(journal, 5)
        with pytest.raises(EpgError, match="no whole session record"):
            compact_live_map(path)
        assert journal.read_bytes() == damaged

    @settings(max_examples=10, deadline=None, derandomize=True,
              suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(where=st.floats(0.0, 1.0), truncate=st.booleans())
    def test_random_damage_recovers_what_the_checksums_allow(self, crashed: tuple[Path, set[int]],
                                                             tmp_path_factory: pytest.TempPathFactory,
                                                             where: float, truncate: bool) -> None:
        """A flipped byte anywhere costs at most one visit's frames (measured: 0-11 of 84, median
        1, over 40 flips spread over a 90-frame journal); a truncation is a crash (a prefix
        recovered); the session record damaged is a clean error, the journal untouched; no
        recovered frame differs from the one sent."""
        folder = tmp_path_factory.mktemp("j")
        shutil.copytree(crashed[0], folder, dirs_exist_ok=True)
        path, journal = folder / "walk.epg", live_paths(folder / "walk.epg")[1]
        original, size = frame_records(journal), journal.stat().st_size
        session_end = read_journal(journal).records[0].end
        offset = min(int(where * size), size - 1)
        if truncate:
            with open(journal, "r+b") as f:
                f.truncate(offset)
            damaged = journal.read_bytes()
        else:
            damaged = flip_byte(journal, offset)
        try:
            live = LiveMap(path)
        except EpgError:
            assert offset < session_end and journal.read_bytes() == damaged
            return
        recovered = frame_records(journal)
        assert all(original[seq] == meta for seq, meta in recovered.items())
        if truncate:
            assert sorted(recovered) == list(range(len(recovered)))
        else:
            assert len(crashed[1] - set(recovered)) <= 12
            kept = [p for p in folder.iterdir() if ".journal.damaged-" in p.name]
            assert not kept or kept[0].read_bytes() == damaged
        live.close()
        assert verify_map(path).ok


@pytest.fixture(scope="module")
def crashed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, set[int]]:
    """A crashed 90-frame live map's folder, and the frames a clean replay of it recovers."""
    folder = tmp_path_factory.mktemp("crashed")
    crashed_live_map(folder / "map", 90, seed=11)
    replay = tmp_path_factory.mktemp("replay")
    shutil.copytree(folder / "map", replay, dirs_exist_ok=True)
    LiveMap(replay / "walk.epg").close(compact=False)
    return folder / "map", set(frame_records(live_paths(replay / "walk.epg")[1]))
