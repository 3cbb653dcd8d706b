"""Live maps through the server: `epg live` into `epg serve --live-dir`, the HTTP ingest API,
and kill -9 during ingest (docs/design.md section 25)."""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import random
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from hardening import register_word_encoder
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from epg.errors import EpgError
from epg.graph.epg import HELD_OUT_POSE
from epg.graph.scene import graph_scene_cloud
from epg.graph.storage import load_map, verify_map
from epg.io.journal import scan
from epg.mapping import build
from epg.serve.server import ServerThread
from epg.serve.service import MapService
from epg.tasks.live import LiveMap, create_live_map, live_paths

STARTUP_S = 120.0
ENCODERS = ["--semantic", "none", "--localization", "color-histogram"]


def start_serve(live_dir: Path, log: Path) -> tuple[subprocess.Popen[str], str]:
    with open(log, "w") as err:
        process = subprocess.Popen([sys.executable, "-m", "epg.cli.main", "serve", "--live-dir",
                                    str(live_dir), "--port", "0"],
                                   stdout=subprocess.PIPE, stderr=err, text=True)
    assert process.stdout is not None
    ready, _, _ = select.select([process.stdout], [], [], STARTUP_S)
    line = process.stdout.readline() if ready else ""
    match = re.search(r"http://127\.0\.0\.1:\d+", line)
    assert match, line + log.read_text()
    return process, match.group(0)


def assert_same_nodes(live: Path, offline: Path) -> None:
    a, b = load_map(live, verify=True), load_map(offline, verify=True)
    np.testing.assert_array_equal(a.keys, b.keys)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-6)
    np.testing.assert_allclose(a.embeddings["localization"].astype(np.float32),
                               b.embeddings["localization"].astype(np.float32), atol=1e-3)
    np.testing.assert_array_equal(a.edges, b.edges)


@pytest.mark.slow
def test_epg_live_into_epg_serve(small_world: Path, tmp_path: Path) -> None:
    walk = small_world / "walk1"
    live_dir = tmp_path / "live"
    live_dir.mkdir()
    server, url = start_serve(live_dir, tmp_path / "serve.log")
    streamer = None
    try:
        streamer = subprocess.Popen([sys.executable, "-m", "epg.cli.main", "live", str(walk), "--to", url,
                                     "--map", "w1", *ENCODERS, "--rate", "3", "--scene-cloud"],
                                    stderr=subprocess.PIPE, text=True)
        first_image = sorted((walk / "images").iterdir())[0].read_bytes()
        found_during_ingest = False
        with httpx.Client(base_url=url, timeout=60) as client:
            deadline = time.monotonic() + STARTUP_S
            while streamer.poll() is None and time.monotonic() < deadline:
                info = client.get("/api/maps/w1")
                driving = info.status_code == 200 and info.json()["live"]["frames"] < 380
                if driving and info.json()["nodes"] >= 5:
                    reply = client.post("/api/query", data={"map": "w1", "k": "1"},
                                        files={"image": ("q.jpg", first_image, "image/jpeg")})
                    assert reply.status_code == 200, reply.text
                    top = reply.json()["results"][0]
                    assert top["score"] > 0.95
                    found_during_ingest = True
                    break
                time.sleep(0.1)
            assert streamer.wait(timeout=STARTUP_S) == 0, streamer.stderr.read() if streamer.stderr else ""
            assert found_during_ingest
            info = client.get("/api/maps/w1").json()
            assert info["live"]["queue_depth"] == 0 and info["live"]["frames"] == 400
            assert client.get("/api/maps/w1/nodes/0/image").status_code == 200
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=STARTUP_S) == 0
    finally:
        for process in (streamer, server):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()
    assert not live_paths(live_dir / "w1.epg")[1].exists() and verify_map(live_dir / "w1.epg").ok
    build.main([walk], tmp_path / "offline.epg", semantic="none", localization="color-histogram",
               progress=False, scene_cloud=0.05)
    assert_same_nodes(live_dir / "w1.epg", tmp_path / "offline.epg")
    ours, theirs = (graph_scene_cloud(load_map(p)) for p in (live_dir / "w1.epg", tmp_path / "offline.epg"))
    assert ours is not None and theirs is not None
    distance, _ = cKDTree(theirs.points).query(ours.points)
    assert np.median(distance) < 0.05, "the nodes' fused depth lies off the offline build's cloud"


class TestIngestApi:
    def test_frames_bad_input_and_busy(self, tmp_path: Path) -> None:
        service = MapService({}, live_dir=tmp_path, warm=False, queue_limit=0)
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=30) as client:
            made = client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                  "localization": "color-histogram"})
            assert made.status_code == 200, made.text
            again = client.post("/api/maps", json={"name": "m"})
            assert again.status_code == 400 and "exists" in again.json()["error"]
            vlad = client.post("/api/maps", json={"name": "v", "semantic": "none",
                                                  "localization": "rootsift-vlad"})
            assert vlad.status_code == 400 and "vocabulary" in vlad.json()["error"]
            image = np.zeros((4, 6, 3), np.uint8).tobytes()
            record = {"stamp": 0.0, "pose": np.eye(4).tolist(), "image": "c", "raw": [6, 4],
                      "intrinsics": {"fx": 5, "fy": 5, "cx": 3, "cy": 2, "width": 6, "height": 4}}
            wrong_part = json.dumps([record | {"image": "x"}])
            missing = client.post("/api/maps/m/frames", data={"frames": wrong_part},
                                  files={"c": ("c", image)})
            assert missing.status_code == 400 and "no file part" in missing.json()["error"]
            busy = client.post("/api/maps/m/frames", data={"frames": json.dumps([record])},
                               files={"c": ("c", image)})
            assert busy.status_code == 429 and int(busy.headers["retry-after"]) >= 1
            no_pose = client.post("/api/maps/m/frames", files={"c": ("c", image)},
                                  data={"frames": json.dumps([{"stamp": 0, "image": "c"}])})
            assert no_pose.status_code == 400
            assert client.get("/api/maps/m").json()["live"]["queue_limit"] == 0
        service.close()

    def test_frames_are_acknowledged_and_queries_see_them(self, tmp_path: Path) -> None:
        service = MapService({}, live_dir=tmp_path, warm=False)
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=30) as client:
            assert client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                  "localization": "color-histogram"}).status_code == 200
            intr = {"fx": 5, "fy": 5, "cx": 3, "cy": 2, "width": 6, "height": 4}
            records, files = [], {}
            for i in range(20):
                records.append({"stamp": i * 0.5, "position": [i * 0.5, 0, 0], "quaternion": [0, 0, 0, 1],
                                "image": f"c{i}", "raw": [6, 4], "intrinsics": intr})
                files[f"c{i}"] = (f"c{i}", np.full((4, 6, 3), i * 10, np.uint8).tobytes())
            reply = client.post("/api/maps/m/frames", data={"frames": json.dumps(records)}, files=files)
            assert reply.status_code == 200, reply.text
            acks = reply.json()["acks"]
            assert [a["seq"] for a in acks] == list(range(20)) and acks[0]["action"] == "new_cell"
            assert service.maps["m"].live is not None and service.maps["m"].live.wait_encoded()
            nodes = client.get("/api/maps/m/nodes").json()["nodes"]
            assert len(nodes) >= 5
            compacted = client.post("/api/maps/m/compact")
            assert compacted.status_code == 200 and compacted.json()["nodes"] == len(nodes) + 1  # open visit
            assert live_paths(tmp_path / "m.epg")[1].stat().st_size < 200  # a fresh session's journal
            frames = client.post("/api/maps/nope/frames", data={"frames": "[]"})
            assert frames.status_code == 404
        service.close()
        assert verify_map(tmp_path / "m.epg").ok

    def test_a_corrected_trajectory_moves_the_live_map(self, tmp_path: Path) -> None:
        """PUT /api/maps/NAME/trajectory: the journal is folded, every node moves with its frame
        by its stamp (here SLAM found the walk 1 m further in y), the map stays a verified live
        map, and later frames (in the corrected frame) form a new session."""
        from epg.mapping.correct import CorrectionReport
        from epg.tasks.schema import Correction
        assert set(Correction.__annotations__) == set(CorrectionReport.__dataclass_fields__)
        service = MapService({}, live_dir=tmp_path, warm=False)
        intr = {"fx": 5, "fy": 5, "cx": 3, "cy": 2, "width": 6, "height": 4}

        def send(start: int, stop: int, dy: float = 0.0) -> httpx.Response:
            records = [{"stamp": i * 0.5, "position": [i * 0.5, dy, 0], "quaternion": [0, 0, 0, 1],
                        "image": f"c{i}", "raw": [6, 4], "intrinsics": intr} for i in range(start, stop)]
            files = {f"c{i}": (f"c{i}", np.full((4, 6, 3), i * 8, np.uint8).tobytes())
                     for i in range(start, stop)}
            return client.post("/api/maps/m/frames", data={"frames": json.dumps(records)}, files=files)

        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=60) as client:
            assert client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                  "localization": "color-histogram"}).status_code == 200
            assert send(0, 20).status_code == 200
            live = service.maps["m"].live
            assert live is not None and live.wait_encoded()
            before = client.get("/api/maps/m/nodes").json()["nodes"]
            tum = "# stamp tx ty tz qx qy qz qw\n" + "".join(
                f"{i * 0.25} {i * 0.25} 1.0 0 0 0 0 1\n" for i in range(40))
            reply = client.put("/api/maps/m/trajectory", content=tum, headers={"content-type": "text/plain"})
            assert reply.status_code == 200, reply.text
            corrected = reply.json()["corrected"]
            assert corrected["approximate"] and corrected["not_covered"] == 0
            assert corrected["nodes_before"] == len(before) + 1  # the open visit, folded
            after = client.get("/api/maps/m/nodes").json()["nodes"]
            assert len(after) == corrected["nodes_after"]
            moved = {round(n["position"][0], 3): n["position"][1] for n in after}
            assert all(abs(y - 1.0) < 1e-3 for y in moved.values()), moved
            assert reply.json()["live"]["frames"] == 0
            more = send(20, 30, dy=1.0)
            assert more.status_code == 200 and more.json()["live"]["session"] == 1
            bad = client.put("/api/maps/m/trajectory", content="0 1 2\n")
            assert bad.status_code == 400 and "line 1" in bad.json()["error"]
            assert client.put("/api/maps/nope/trajectory", content=tum).status_code == 404
            live._compacting = True  # a compaction in progress: a correction or compaction waits
            whole = "".join(f"{i * 0.25} {i * 0.25} 1.0 0 0 0 0 1\n" for i in range(60))
            again = client.put("/api/maps/m/trajectory", content=whole)
            for busy in (again, client.post("/api/maps/m/compact")):
                assert busy.status_code == 429 and int(busy.headers["retry-after"]) >= 1, busy.text
            live._compacting = False
        service.close()
        assert verify_map(tmp_path / "m.epg").ok
        graph = load_map(tmp_path / "m.epg")
        assert graph.build["corrected"]["approximate"] and len(graph.sequences) == 2
        assert np.abs(graph.poses[:, 1, 3] - 1.0).max() < 1e-3


def _ingest_child(folder: str, frames: int, ack_fd: int) -> None:
    """Feed the walk's frames (from the first not yet accepted) and report each ack. The child
    is forked from a pytest process whose earlier tests started FAISS's OpenMP pool, which a
    fork does not carry over (searches in the child crashed): it searches on one thread."""
    import faiss
    from test_builder import INTRINSICS, walk_sequence

    faiss.omp_set_num_threads(1)

    live = LiveMap(Path(folder) / "walk.epg")
    seq = walk_sequence(frames, seed=8)
    for frame in list(seq.frames())[live.folded_frames + live.seq:]:
        ack = live.add(frame.image(), frame.pose, frame.timestamp, intrinsics=INTRINSICS)
        os.write(ack_fd, f"{ack.seq} {live.durable_seq}\n".encode())
    live.close()
    os.write(ack_fd, b"done\n")


@pytest.mark.slow
def test_kill_9_during_ingest_loses_at_most_the_window(tmp_path: Path) -> None:
    """20+ kills at random moments (ingest, encoding, compaction: after a random time or a
    random number of acknowledged frames, whichever comes first, so a fast machine cannot
    finish the walk in fewer kills); every restart replays the
    journal, keeps every frame up to the last durable_seq and loses at most the 1 s window of
    acknowledged frames, and the final map is the offline build of the walk."""
    frames = 600
    create_live_map(tmp_path, "walk", semantic="none", localization="color-histogram").close(compact=False)
    context = multiprocessing.get_context("fork")
    rng = random.Random(3)
    acked, durable, kills, finished = -1, -1, 0, False
    deadline = time.monotonic() + 300
    while not finished and time.monotonic() < deadline:
        read_fd, write_fd = os.pipe()
        child = context.Process(target=_ingest_child, args=(str(tmp_path), frames, write_fd))
        child.start()
        os.close(write_fd)
        stop_at = time.monotonic() + (rng.uniform(0.05, 1.2) if kills < 22 else 120)
        ack_budget = rng.randint(5, 25) if kills < 22 else frames
        buffer = b""
        while time.monotonic() < stop_at and child.is_alive() and buffer.count(b"\n") < ack_budget:
            ready, _, _ = select.select([read_fd], [], [], 0.02)
            if ready:
                buffer += os.read(read_fd, 65536)
        if child.is_alive():
            os.kill(child.pid or 0, signal.SIGKILL)
            kills += 1
        child.join()
        buffer += _drain(read_fd)
        os.close(read_fd)
        lines = buffer.decode().splitlines()
        finished = "done" in lines
        pairs = [tuple(int(v) for v in line.split()) for line in lines if line != "done"]
        if pairs:
            assert durable + 1 <= pairs[0][0] <= acked + 1, "a durable frame was lost"
            assert pairs[0][0] >= acked + 1 - 31, "lost more than the 1 s window of 30 Hz frames"
            acked, durable = max(acked, pairs[-1][0]), max(durable, pairs[-1][1])
        journal = live_paths(tmp_path / "walk.epg")[1]
        if journal.exists():
            records, _, _ = scan(journal)
            assert records, "the journal lost its session record"
        assert verify_map(tmp_path / "walk.epg").ok
    assert finished and kills >= 20 and acked == frames - 1
    from test_builder import walk_sequence

    from epg.encoders.histogram import ColorHistogramEncoder
    from epg.graph.storage import save_map
    from epg.mapping.builder import SequenceInput, build_map

    offline, _ = build_map([SequenceInput(walk_sequence(frames, seed=8))],
                           {"localization": ColorHistogramEncoder()}, progress=False)
    save_map(offline, tmp_path / "offline.epg")
    assert_same_nodes(tmp_path / "walk.epg", tmp_path / "offline.epg")


def _drain(fd: int) -> bytes:
    data = b""
    while True:
        ready, _, _ = select.select([fd], [], [], 0)
        chunk = os.read(fd, 65536) if ready else b""
        if not chunk:
            return data
        data += chunk


INTR = {"fx": 5, "fy": 5, "cx": 3, "cy": 2, "width": 6, "height": 4}


def frames_form(start: int, stop: int, step: float = 0.5) -> tuple[dict, dict]:
    """Form data and files of frames start..stop of a straight walk, `step` metres apart and
    0.5 s (raw 6x4 RGB)."""
    records = [{"stamp": i * 0.5, "position": [i * step, 0, 0], "quaternion": [0, 0, 0, 1], "image": f"c{i}",
                "raw": [6, 4], "intrinsics": INTR} for i in range(start, stop)]
    files = {f"c{i}": (f"c{i}", np.full((4, 6, 3), i * 8 % 256, np.uint8).tobytes())
             for i in range(start, stop)}
    return {"frames": json.dumps(records)}, files


def one_line_4xx(reply: httpx.Response) -> str:
    assert 400 <= reply.status_code < 500, (reply.status_code, reply.text)
    message = reply.json()["error"]
    assert isinstance(message, str) and "\n" not in message
    return message


class TestHostileClients:
    """Issue 35: every bad field is a 4xx with a one-line message and takes nothing; a new
    live map answers queries; SIGTERM compacts; a file copied over a live map is kept."""

    def test_bad_fields_are_4xx_and_take_nothing(self, tmp_path: Path) -> None:
        service = MapService({}, live_dir=tmp_path, warm=False)
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=30) as client:
            fields = {"name": "m", "semantic": "none", "localization": "color-histogram", "up": "notjson"}
            made = client.post("/api/maps", data=fields, files={"x": ("x", b"")})
            assert "'up' must be JSON" in one_line_4xx(made)
            assert client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                  "localization": "color-histogram"}).status_code == 200
            image = np.zeros((4, 6, 3), np.uint8).tobytes()
            good = {"stamp": 1.0, "pose": np.eye(4).tolist(), "image": "c", "raw": [6, 4], "intrinsics": INTR}
            hostile = [{"pose": [[1, 0, 0, 0], [0, 1, 0]]}, {"intrinsics": {k: v for k, v in INTR.items()
                                                                           if k != "fx"}},
                       {"intrinsics": INTR | {"width": math.nan}}, {"intrinsics": INTR | {"width": math.inf}},
                       {"intrinsics": INTR | {"fx": 1e9}}, {"stamp": 1e308}, {"stamp": -5.0},
                       {"depth": "d", "depth_raw": True, "intrinsics": INTR | {"width": 0}},
                       {"depth": "d", "depth_raw": True, "intrinsics": INTR | {"height": -4}},
                       {"raw": [-6, -4]}, {"raw": [0, 4]}]
            for change in hostile:
                body = json.dumps([good | change])  # json writes NaN and Infinity, as a hostile client may
                one_line_4xx(client.post("/api/maps/m/frames", data={"frames": body},
                                         files={"c": ("c", image), "d": ("d", b"")}))
            junk = json.dumps([good | {"raw": None, "stamp": 0.5}, good | {"raw": None, "image": "j"}])
            one_line_4xx(client.post("/api/maps/m/frames", data={"frames": junk},
                                     files={"c": ("c", b"\x89PNG"), "j": ("j", b"junk")}))
            assert client.get("/api/maps/m").json()["live"]["frames"] == 0
            ok = client.post("/api/maps/m/frames", data={"frames": json.dumps([good])},
                             files={"c": ("c", image)})
            assert ok.status_code == 200 and [a["seq"] for a in ok.json()["acks"]] == [0]
            for since in ("-1", "nan", "1e308"):
                one_line_4xx(client.get("/api/maps/m/changes", params={"since": since}))
            self._fuzz(client, service)
        service.close()
        assert verify_map(tmp_path / "m.epg").ok

    @staticmethod
    def _fuzz(client: httpx.Client, service: MapService) -> None:
        """Random values in a frame record's fields: 200 or a one-line 4xx, and a refused
        record takes nothing."""
        live = service.live("m")
        values = (st.none() | st.booleans() | st.floats(allow_nan=True, allow_infinity=True)
                  | st.integers(-10**20, 10**20) | st.text(max_size=5)
                  | st.lists(st.floats(-1e3, 1e3) | st.integers(-3, 3), max_size=5)
                  | st.lists(st.lists(st.floats(-2, 2), max_size=5), max_size=5))
        fields = st.sampled_from(["stamp", "pose", "position", "quaternion", "raw", "depth_scale",
                                  "intrinsics", "image", "depth", "depth_raw", "frame_id"])
        stamp = [10.0]

        @settings(max_examples=40, deadline=None, derandomize=True)
        @given(changes=st.dictionaries(fields, values, min_size=1, max_size=3),
               camera=st.dictionaries(st.sampled_from(list(INTR)), values, max_size=2))
        def one(changes: dict, camera: dict) -> None:
            stamp[0] += 1.0
            record = {"stamp": stamp[0], "pose": np.eye(4).tolist(), "image": "c", "raw": [6, 4],
                      "intrinsics": INTR | camera} | changes
            frames = live.seq
            reply = client.post("/api/maps/m/frames", data={"frames": json.dumps([record])},
                                files={"c": ("c", np.zeros((4, 6, 3), np.uint8).tobytes())})
            if reply.status_code == 200:
                assert live.seq == frames + 1
            else:
                one_line_4xx(reply)
                assert live.seq == frames

        one()

    def test_queries_on_a_new_live_map_answer_not_found(self, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
        register_word_encoder(monkeypatch)
        service = MapService({}, live_dir=tmp_path, warm=False)
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=30) as client:
            assert client.post("/api/maps", json={"name": "m", "semantic": "words",
                                                  "localization": "color-histogram"}).status_code == 200
            text = client.post("/api/query", json={"map": "m", "text": "a cat", "k": 3})
            assert text.status_code == 200 and text.json()["found"] is False, text.text
            ask = client.post("/api/ask", json={"map": "m", "question": "where is the cat?"})
            assert ask.status_code == 200 and ask.json()["found"] is False, ask.text
            route = client.post("/api/navigate", json={"map": "m", "goal": "cat",
                                                       "start": {"x": 0, "y": 0, "z": 0}})
            assert route.status_code == 200 and route.json()["waypoints"] == [], route.text
            jpeg = cv2.imencode(".jpg", np.zeros((4, 6, 3), np.uint8))[1].tobytes()
            where = client.post("/api/locate", data={"map": "m"}, files={"image": ("q.jpg", jpeg)})
            assert where.status_code == 200 and where.json()["verdict"] == "unknown", where.text
            seen = client.post("/api/query", data={"map": "m"}, files={"image": ("q.jpg", jpeg)})
            assert seen.status_code == 200 and seen.json()["results"] == [], seen.text
        service.close()

    def test_sigterm_compacts_like_ctrl_c(self, tmp_path: Path) -> None:
        live_dir = tmp_path / "live"
        live_dir.mkdir()
        server, url = start_serve(live_dir, tmp_path / "serve.log")
        try:
            with httpx.Client(base_url=url, timeout=60) as client:
                assert client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                      "localization": "color-histogram"}).status_code == 200
                assert client.post("/api/maps/m/frames", data=frames_form(0, 20)[0],
                                   files=frames_form(0, 20)[1]).status_code == 200
            server.send_signal(signal.SIGTERM)
            assert server.wait(timeout=STARTUP_S) == 0, (tmp_path / "serve.log").read_text()
        finally:
            if server.poll() is None:
                server.kill()
                server.wait()
        assert not live_paths(live_dir / "m.epg")[1].exists(), (tmp_path / "serve.log").read_text()
        assert load_map(live_dir / "m.epg", verify=True).build["live"]["frames"] == 20

    def test_a_file_copied_over_a_live_map_is_stale_and_kept(self, tmp_path: Path) -> None:
        service = MapService({}, live_dir=tmp_path, warm=False)
        other = tmp_path / "other"
        other.mkdir()
        create_live_map(other, "x", semantic="none", localization="color-histogram").close()
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=30) as client:
            created = client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                     "localization": "color-histogram"}).json()
            assert client.post("/api/maps/m/frames", data=frames_form(0, 20)[0],
                               files=frames_form(0, 20)[1]).status_code == 200
            compacted = client.post("/api/maps/m/compact").json()
            assert compacted["file_bytes"] == (tmp_path / "m.epg").stat().st_size != created["file_bytes"]
            assert not compacted["stale"]
            assert client.post("/api/maps/m/frames", data=frames_form(20, 30)[0],
                               files=frames_form(20, 30)[1]).status_code == 200
            shutil.copyfile(other / "x.epg", tmp_path / "m.epg")
            copied = (tmp_path / "m.epg").read_bytes()
            entry = next(m for m in client.get("/api/maps").json() if m["name"] == "m")
            assert entry["stale"] and entry["changed"], entry
            assert "changed on disk" in one_line_4xx(client.post("/api/maps/m/compact"))
            data, files = frames_form(30, 31)
            more = client.post("/api/maps/m/frames", data=data, files=files)
            assert "changed on disk" in one_line_4xx(more)
        with pytest.raises(EpgError, match="changed on disk"):
            service.close()
        assert (tmp_path / "m.epg").read_bytes() == copied
        assert len(scan(live_paths(tmp_path / "m.epg")[1])[0]) > 10  # the journal is kept

    def test_a_trajectory_is_checked_first_and_identity_keeps_the_extras(self, tmp_path: Path) -> None:
        service = MapService({}, live_dir=tmp_path, warm=False)
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=60) as client:
            assert client.post("/api/maps", json={"name": "m", "semantic": "none",
                                                  "localization": "color-histogram"}).status_code == 200
            for start in range(0, 200, 50):
                data, files = frames_form(start, start + 50, 0.1)
                assert client.post("/api/maps/m/frames", data=data, files=files).status_code == 200
            live = service.live("m")
            assert live.wait_encoded()
            journal, size = live.journal_id, live.journal.size
            for bad in ("0 nan 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n", "0 0 0 0 0 0 0 0\n1 0 0 0 0 0 0 1\n"):
                one_line_4xx(client.put("/api/maps/m/trajectory", content=bad))
                assert (live.journal_id, live.journal.size, live.builder.session) == (journal, size, 0)
            assert client.post("/api/maps/m/compact").status_code == 200
            assert HELD_OUT_POSE in load_map(tmp_path / "m.epg").extras
            identity = "".join(f"{i * 0.5} {i * 0.1} 0 0 0 0 0 1\n" for i in range(200))
            reply = client.put("/api/maps/m/trajectory", content=identity)
            assert reply.status_code == 200 and reply.json()["corrected"]["dropped_extras"] == [], reply.text
        service.close()
        graph = load_map(tmp_path / "m.epg", verify=True)
        assert HELD_OUT_POSE in graph.extras and graph.build["verdict"]["source"] == "held-out"
