"""`epg ros2`: the message types on the wire, pairing and faults, and the participant on a real
(loopback-only) Cyclone DDS bus fed by a publisher process (docs/design.md "ROS 2 participant").

Every DDS test pins CYCLONEDDS_URI to the loopback configuration and uses a domain of its own,
so parallel runs never see each other; every wait is bounded."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from fakes import WordEncoder

pytest.importorskip("cyclonedds")

from epg.data.detect import detect_format, open_sequence
from epg.encoders.base import l2_normalize
from epg.encoders.histogram import ColorHistogramEncoder
from epg.graph.storage import load_map
from epg.mapping.builder import BuildConfig, SequenceInput, build_map
from epg.ros2 import messages as m
from epg.ros2.bus import Bus, dds_topic, domain_id, loopback_config, ros_type_name, take
from epg.ros2.pairing import SIZE, STAMP, TRANSFORM, Drops, Pairer, TfBuffer
from epg.ros2.participant import (
    Participant,
    Ros2Config,
    covariance,
    graph_markers,
    image_problem,
    yaw_pose,
)
from epg.ros2.qos import default_qos, latched_qos
from epg.ros2.sink import BUNDLE_MIN
from epg.tasks.live import LiveMap

WAIT_S = 60.0
_domains = itertools.count((os.getpid() * 7) % 150 + 20)


@pytest.fixture(autouse=True)
def loopback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CYCLONEDDS_URI", loopback_config())


@pytest.fixture
def domain() -> int:
    """A domain id of this test's own (parallel sessions differ by pid)."""
    return 20 + (next(_domains) - 20) % 200


# --- the wire ---------------------------------------------------------------------------------

def _reference_sample(name: str, store: Any, counter: Iterator[int]) -> Any:
    """A rosbags message of type `name` whose every field holds a different value."""
    from rosbags.typesys.store import Nodetype

    def value(node: Any) -> Any:
        kind, detail = node
        if kind == Nodetype.BASE:
            base, n = detail[0], next(counter)
            if base == "string":
                return f"s{n}"
            if base == "bool":
                return bool(n % 2)
            return n + 0.5 if base.startswith("float") else n % 100
        if kind == Nodetype.NAME:
            return _reference_sample(detail, store, counter)
        sub, length = detail
        items = [value(sub) for _ in range(length if kind == Nodetype.ARRAY else 3)]
        if sub[0] == Nodetype.BASE:
            return np.array(items, dtype=np.dtype(sub[1][0]))
        return items

    return store.types[name](**{f: value(t) for f, t in store.fielddefs[name][1]})


def _same(ours: Any, theirs: Any, where: str) -> None:
    if hasattr(theirs, "__dataclass_fields__"):
        for f in dataclasses.fields(ours):
            _same(getattr(ours, f.name), getattr(theirs, f.name), f"{where}.{f.name}")
    elif isinstance(theirs, np.ndarray):
        got = np.frombuffer(ours, np.uint8) if isinstance(ours, bytes) else np.asarray(ours)
        np.testing.assert_array_equal(got, theirs, err_msg=where)
    elif isinstance(theirs, list):
        assert len(ours) == len(theirs), where
        for k, (a, b) in enumerate(zip(ours, theirs)):
            _same(a, b, f"{where}[{k}]")
    else:
        assert ours == theirs, where


class TestWire:
    @pytest.mark.parametrize("store_name", ["ROS2_HUMBLE", "ROS2_JAZZY"])
    @pytest.mark.parametrize("name", sorted(m.ROS_TYPES))
    def test_byte_identical_to_the_ros2_definition(self, name: str, store_name: str) -> None:
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(getattr(Stores, store_name))
        theirs = _reference_sample(name, store, itertools.count(1))
        reference = bytes(store.serialize_cdr(theirs, name))
        ours = m.ROS_TYPES[name].deserialize(reference)
        assert [f.name for f in dataclasses.fields(ours)] == [f for f, _ in store.fielddefs[name][1]]
        _same(ours, theirs, name)
        assert ours.serialize() == reference
        assert store.deserialize_cdr(ours.serialize(), name) is not None
        assert ros_type_name(m.ROS_TYPES[name].__idl_typename__.replace(".", "::")) == name

    def test_every_type_of_the_issue_is_declared(self) -> None:
        wanted = {"builtin_interfaces/msg/Time", "std_msgs/msg/Header", "std_msgs/msg/String",
                  "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo",
                  "tf2_msgs/msg/TFMessage", "geometry_msgs/msg/Pose", "geometry_msgs/msg/PoseStamped",
                  "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/TransformStamped",
                  "nav_msgs/msg/Odometry", "nav_msgs/msg/Path", "visualization_msgs/msg/Marker",
                  "visualization_msgs/msg/MarkerArray"}
        assert wanted <= set(m.ROS_TYPES)

    def test_pixels_are_one_buffer(self) -> None:
        image = m.Image(m.Header(m.Time(1, 2), "cam"), 480, 640, "rgb8", 0, 1920, bytes(range(256)) * 3600)
        back = m.Image.deserialize(image.serialize())
        assert isinstance(back.data, bytes) and back.data == image.data

    def test_names(self) -> None:
        assert dds_topic("/camera/image_raw") == "rt/camera/image_raw"
        assert ros_type_name("sensor_msgs::msg::dds_::Image_") == "sensor_msgs/msg/Image"
        with pytest.raises(Exception, match="not a ROS topic"):
            dds_topic("bad name")
        with pytest.raises(Exception, match="outside"):
            domain_id(233)


# --- pairing and faults (no bus) --------------------------------------------------------------

def _tf(parent: str, child: str, t: float, x: float = 0.0, w: float = 1.0) -> m.TFMessage:
    stamp = m.Time.of_ns(int(t * 1e9))
    return m.TFMessage([m.TransformStamped(m.Header(stamp, parent), child,
                                           m.Transform(m.Vector3(x, 0, 0), m.Quaternion(0, 0, 0, w)))])


def _image(t: float, encoding: str = "rgb8", step: int | None = None, frame: str = "cam") -> m.Image:
    h, w = 4, 6
    item = 2 if encoding == "16UC1" else 3
    step = step or w * item
    return m.Image(m.Header(m.Time.of_ns(int(t * 1e9)), frame), h, w, encoding, 0, step, bytes(h * w * item))


class TestFaults:
    def test_bad_images_are_named_by_kind(self) -> None:
        assert image_problem(_image(0), "colour") is None
        assert image_problem(_image(0, "16UC1"), "depth") is None
        assert image_problem(_image(0, step=25), "colour")[0] == SIZE  # type: ignore[index]
        assert image_problem(_image(0, "yuv422"), "colour")[0] == "encoding"  # type: ignore[index]
        assert image_problem(m.CompressedImage(format="tiff", data=b"x"), "colour")[0] == "encoding"  # type: ignore[index]

    def test_tf_nan_and_backwards_are_dropped(self) -> None:
        drops, tf = Drops(), TfBuffer()
        tf.add(_tf("map", "base", 1.0), False, drops)
        tf.add(_tf("map", "base", 2.0, x=float("nan")), False, drops)
        tf.add(_tf("map", "base", 0.5), False, drops)
        tf.add(_tf("map", "base", 1.5, w=0.0), False, drops)
        assert drops.counts[TRANSFORM] == 2 and drops.counts[STAMP] == 1
        assert len(tf.samples["base"][1]) == 1

    def test_one_log_line_per_kind_per_interval(self) -> None:
        lines: list[str] = []
        drops = Drops(lines.append, every_s=60.0)
        for _ in range(50):
            drops.add(SIZE, "wrong step")
            drops.add(STAMP, "backwards")
        assert len(lines) == 2 and drops.counts == {SIZE: 50, STAMP: 50}
        drops.flush(force=True)
        assert len(lines) == 4 and "49" in lines[2]

    def test_pairs_nearest_depth_within_the_slop(self) -> None:
        drops = Drops()
        pairer = Pairer(fixed_frame="map", slop_s=0.01, wait_s=0.0)
        pairer.tf.add(_tf("map", "cam", 0.0), False, drops)
        pairer.tf.add(_tf("map", "cam", 10.0, x=10.0), False, drops)
        for t in (1.0, 2.0, 3.0):
            pairer.add_colour(int(t * 1e9), _image(t), drops)
        pairer.add_depth(int(1.004e9), _image(1.004, "16UC1"), drops)
        pairer.add_depth(int(1.2e9), _image(1.2, "16UC1"), drops)
        pairer.add_depth(int(3.009e9), _image(3.009, "16UC1"), drops)
        pairer.add_colour(int(2.5e9), _image(2.5), drops)
        out = pairer.release(drops)
        assert [p.stamp_ns for p in out] == [1_000_000_000, 3_000_000_000]
        assert out[0].depth.header.stamp.nanosec == 4_000_000
        np.testing.assert_allclose(out[1].pose[0, 3], 3.0)
        assert drops.counts["unpaired"] == 1 and drops.counts[STAMP] == 1

    def test_answers_in_ros_terms(self) -> None:
        pose = yaw_pose([1, 2, 3], 90.0)
        assert pose.orientation.z == pytest.approx(np.sqrt(0.5))
        tight, loose = np.reshape(covariance(1.0, 1.0), (6, 6)), np.reshape(covariance(0.0, 1.0), (6, 6))
        assert np.all(np.diag(tight) > 0) and np.all(np.diag(loose) > np.diag(tight))
        two = [{"node": 0, "position": [0, 0, 0]}, {"node": 1, "position": [1, 0, 0]}]
        markers = graph_markers({"nodes": two, "edges": [{"a": 0, "b": 1}]}, "map", m.Time())
        assert [len(k.points) for k in markers.markers] == [2, 2]
        box = [{"node": 5, "position": [0, 0, 0]}, {"node": 9, "position": [2, 0, 0]}]
        boxed = graph_markers({"nodes": box, "edges": [{"a": 9, "b": 5}, {"a": 5, "b": 7}]}, "map", m.Time())
        assert [(p.x, p.y) for p in boxed.markers[1].points] == [(2.0, 0.0), (0.0, 0.0)]
        assert markers.markers[0].header.frame_id == "map"


BUSY_WAIT_S = 5.0
"""How long the tests' participants wait for a frame's tf (the default 1 s, as message_filters'
queue, drops a frame whose tf a loaded CI machine's publisher sends more than 1 s after it;
the tests count every frame fed)."""


# --- on the bus -------------------------------------------------------------------------------

class ColourWords(WordEncoder):
    """A text-capable semantic encoder that also encodes images: each image is the word of its
    strongest mean colour channel (red, green or blue); nothing is ever a door."""

    name = "colour-words"
    words: ClassVar[tuple[str, ...]] = ("red", "green", "blue", "door")

    def encode(self, images: Any) -> np.ndarray:
        rows = []
        for image in images:
            strongest = int(np.argmax(np.asarray(image, np.float64).reshape(-1, 3).mean(axis=0)))
            rows.append([1.0 if k == strongest else 0.05 for k in range(len(self.words))])
        return l2_normalize(np.array(rows, np.float32))


@pytest.fixture
def colour_words(monkeypatch: pytest.MonkeyPatch) -> None:
    from epg.encoders import base

    real = base.registered_encoders
    monkeypatch.setattr(base, "registered_encoders", lambda: {**real(), "colour-words": ColourWords})


def publish(dataset: Path, domain: int, *flags: str) -> subprocess.Popen[str]:
    """The publisher helper process (`epg ros2 replay`)."""
    return subprocess.Popen([sys.executable, "-m", "epg.cli.main", "ros2", "replay", str(dataset),
                             "--domain", str(domain),
                             "--wait", "30", *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=os.environ.copy())


def finish(process: subprocess.Popen[str]) -> int:
    out, err = process.communicate(timeout=WAIT_S)
    assert process.returncode == 0, err
    return int(out.strip().splitlines()[-1])


def running(participant: Participant) -> tuple[threading.Event, threading.Thread]:
    stop = threading.Event()
    return stop, participant.start(stop)


def wait_until(check: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.05)
    return False


def offline_nodes(dataset: Path) -> Any:
    """`epg build` of the dataset (the grid sampling does not depend on the encoders)."""
    sequence = open_sequence(dataset, detect_format(dataset))
    graph, _ = build_map([SequenceInput(sequence)], {"localization": ColorHistogramEncoder()}, BuildConfig(),
                         progress=False)
    return graph


def assert_matches_build(live_map: Path, offline: Any) -> None:
    graph = load_map(live_map, verify=True)
    assert len(graph) == len(offline)
    np.testing.assert_array_equal(graph.keys, offline.keys)
    np.testing.assert_allclose(graph.poses, offline.poses, atol=1e-5)


@pytest.mark.slow
def test_live_dir_map_matches_build_through_a_restart_and_bad_messages(
        small_world: Path, tmp_path: Path, domain: int) -> None:
    walk = small_world / "walk1"
    config = Ros2Config("walk", wait_s=BUSY_WAIT_S, live_dir=tmp_path, domain=domain, backlog=1000,
                        create={"semantic": "none", "localization": "color-histogram"})
    participant = Participant(config)
    first = publish(walk, domain, "--frames", "0:200", "--rate", "2", "--bad")
    stop, thread = running(participant)
    try:
        assert finish(first) == 200
        assert wait_until(lambda: participant.counters.fed >= 200, 20.0), participant.summary()
        second = publish(walk, domain, "--frames", "200:", "--rate", "2")
        assert finish(second) == 200
        assert wait_until(lambda: participant.counters.fed >= 400, 20.0), participant.summary()
    finally:
        stop.set()
        thread.join(timeout=WAIT_S)
        participant.close()
    assert participant.counters.fed == 400, participant.summary()
    dropped = participant.drops.to_json()
    assert all(dropped.get(kind) for kind in (SIZE, "encoding", TRANSFORM, STAMP)), dropped
    assert participant.counters.backlog_dropped == 0 and participant.counters.graphs > 0
    assert_matches_build(tmp_path / "walk.epg", offline_nodes(walk))


class Listener:
    """A test's own node on the bus: writes questions, collects the answers."""

    def __init__(self, domain: int) -> None:
        self.bus = Bus(domain)
        self.ask = self.bus.writer("/epg/query", m.String, default_qos())
        self.readers = {"goal": (self.bus.reader("/epg/goal", m.PoseStamped, default_qos()), m.PoseStamped),
                        "path": (self.bus.reader("/epg/path", m.Path, default_qos()), m.Path),
                        "status": (self.bus.reader("/epg/status", m.String, default_qos()), m.String),
                        "graph": (self.bus.reader("/epg/graph", m.MarkerArray, latched_qos()), m.MarkerArray),
                        "pose": (self.bus.reader("/epg/pose", m.PoseWithCovarianceStamped, default_qos()),
                                 m.PoseWithCovarianceStamped)}
        self.got: dict[str, list[Any]] = {k: [] for k in self.readers}

    def poll(self) -> None:
        for kind, (reader, msgtype) in self.readers.items():
            self.got[kind] += take(reader, msgtype)[0]

    def question(self, text: str, timeout_s: float = 20.0) -> dict[str, Any]:
        """Ask until the status answers (the first write may precede discovery)."""
        before = len(self.got["status"])
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.ask.write(m.String(text))
            if wait_until(lambda: (self.poll(), len(self.got["status"]) > before)[1], 1.0):
                return dict(json.loads(self.got["status"][-1].data))
        raise AssertionError(f"no status for '{text}'")

    def close(self) -> None:
        self.bus.close()


@pytest.mark.slow
def test_questions_on_the_bus_through_a_server(small_world: Path, tmp_path: Path, domain: int,
                                                colour_words: None) -> None:
    from epg.serve.server import ServerThread
    from epg.serve.service import MapService

    walk = small_world / "walk1"
    service = MapService({}, live_dir=tmp_path, warm=False)
    listener = Listener(domain)
    with ServerThread(service) as server:
        config = Ros2Config("walk", wait_s=BUSY_WAIT_S, url=server.url, domain=domain, backlog=1000,
                            create={"semantic": "colour-words", "localization": "color-histogram"})
        participant = Participant(config)
        publisher = publish(walk, domain, "--frames", "0:200", "--rate", "4")
        stop, thread = running(participant)
        try:
            assert finish(publisher) == 200
            assert wait_until(lambda: participant.counters.fed >= 200, 20.0), participant.summary()
            live = service.live("walk")
            assert live.wait_encoded(30.0)
            search = live.search()
            word = ColourWords.words[int(np.argmax(search.graph.embeddings["semantic"][0]))]
            found = listener.question(word)
            assert found["found"] is True and found["goal"] is not None, found
            assert wait_until(lambda: (listener.poll(), bool(listener.got["goal"]))[1], 5.0)
            goal = listener.got["goal"][-1]
            np.testing.assert_allclose([goal.pose.position.x, goal.pose.position.y, goal.pose.position.z],
                                       found["goal"]["position"], atol=1e-9)
            assert goal.header.frame_id == "odom"  # no map frame on this bus: odom (REP-105)
            assert wait_until(lambda: (listener.poll(), bool(listener.got["path"]))[1], 5.0)
            assert len(listener.got["path"][-1].poses) == len(found["waypoints"])
            assert participant.sink.navigate(word, *_start(participant)) == found
            goals = len(listener.got["goal"])
            absent = listener.question("door")
            assert absent["found"] is False and "does not hold" in (absent.get("warning") or ""), absent
            time.sleep(1.0)
            listener.poll()
            assert len(listener.got["goal"]) == goals
            assert listener.got["graph"] and len(listener.got["graph"][-1].markers[0].points) > 5
            participant._fresh = BUNDLE_MIN
            poses = participant.counters.poses
            located = participant.publish_pose()
            assert located is not None and "verdict" in located, located
            assert participant.counters.poses == poses + (located.get("known") is True)
            if located.get("known") is True:
                assert wait_until(lambda: (listener.poll(), bool(listener.got["pose"]))[1], 5.0)
                cov = np.reshape(listener.got["pose"][-1].pose.covariance, (6, 6))
                assert np.all(np.linalg.eigvalsh(cov) > 0)
        finally:
            stop.set()
            thread.join(timeout=WAIT_S)
            participant.close()
            listener.close()
    service.close()


def _start(participant: Participant) -> tuple[list[float], float]:
    from epg.geometry.poses import pose_yaw_pitch

    pose = participant.latest_pose
    assert pose is not None
    return pose[:3, 3].tolist(), float(np.degrees(pose_yaw_pitch(pose, (0, 0, 1))[0][0]))


@pytest.mark.slow
def test_sigterm_keeps_every_visible_node_and_topics_lists_the_bus(
        small_world: Path, tmp_path: Path, domain: int) -> None:
    walk = small_world / "walk1"
    env = os.environ.copy()
    command = [sys.executable, "-m", "epg.cli.main", "ros2", "--map", "walk", "--live-dir", str(tmp_path),
               "--domain", str(domain), "--semantic", "none", "--localization", "color-histogram"]
    node = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    publisher = publish(walk, domain, "--rate", "1")
    listener = Listener(domain)
    try:
        def visible() -> int:
            listener.poll()
            graphs = listener.got["graph"]
            return len(graphs[-1].markers[0].points) if graphs else 0

        assert wait_until(lambda: visible() >= 5, WAIT_S), node.stderr.read() if node.poll() else ""
        topics = subprocess.run([sys.executable, "-m", "epg.cli.main", "ros2", "topics", "--seconds", "4",
                                 "--json", "--domain", str(domain)], capture_output=True, text=True,
                                timeout=WAIT_S, env=env)
        assert topics.returncode == 0, topics.stderr
        listed = {t["topic"]: t for t in json.loads(topics.stdout)}
        assert listed["/camera/color/image_raw"]["type"] == "sensor_msgs/msg/Image"
        assert listed["/camera/color/image_raw"]["rate_hz"] > 5
        assert listed["/tf"]["type"] == "tf2_msgs/msg/TFMessage"

        seen = visible()
        node.send_signal(signal.SIGTERM)
        _, err = node.communicate(timeout=WAIT_S)
        assert node.returncode in (0, 130) and "Traceback" not in err, err
        assert "reading image /camera/color/image_raw (the only colour topic)" in err
    finally:
        for process in (node, publisher):
            if process.poll() is None:
                process.kill()
                process.communicate()
        listener.close()
    with LiveMap(tmp_path / "walk.epg") as reopened:
        assert reopened.wait_encoded(30.0)
        assert len(reopened.search().graph) >= seen


@pytest.mark.realdata
@pytest.mark.slow
def test_redkitchen_slice_matches_build(redkitchen: Path, tmp_path: Path, domain: int) -> None:
    sequence = open_sequence(redkitchen, detect_format(redkitchen))
    up = [float(v) for v in np.asarray(sequence.up)]
    config = Ros2Config("kitchen", wait_s=BUSY_WAIT_S, live_dir=tmp_path, domain=domain, backlog=1000,
                        create={"semantic": "none", "localization": "color-histogram", "up": up})
    participant = Participant(config)
    publisher = publish(redkitchen, domain, "--frames", "0:90", "--rate", "1")
    stop, thread = running(participant)
    try:
        assert finish(publisher) == 90
        assert wait_until(lambda: participant.counters.fed >= 90, 20.0), participant.summary()
    finally:
        stop.set()
        thread.join(timeout=WAIT_S)
        participant.close()
    graph = load_map(tmp_path / "kitchen.epg", verify=True)
    offline, _ = build_map([SequenceInput(sequence, frames=slice(0, 90))],
                           {"localization": ColorHistogramEncoder()}, BuildConfig(grid=graph.grid),
                           progress=False)
    assert len(graph) == len(offline)
    np.testing.assert_allclose(graph.poses, offline.poses, atol=1e-5)


@pytest.mark.slow
def test_compressed_colour_without_depth(small_world: Path, tmp_path: Path, domain: int) -> None:
    walk = small_world / "walk1"
    lines: list[str] = []
    config = Ros2Config("jpeg", wait_s=BUSY_WAIT_S, live_dir=tmp_path, domain=domain, backlog=1000,
                        create={"semantic": "none", "localization": "color-histogram"})
    participant = Participant(config, lines.append)
    publisher = publish(walk, domain, "--frames", "0:60", "--rate", "4", "--compressed", "--no-depth")
    stop, thread = running(participant)
    try:
        assert finish(publisher) == 60
        assert wait_until(lambda: participant.counters.fed >= 60, 20.0), participant.summary()
    finally:
        stop.set()
        thread.join(timeout=WAIT_S)
        participant.close()
    assert participant.choice is not None and participant.choice.image == "/camera/color/image_raw/compressed"
    assert participant.choice.depth is None
    assert any("(the only colour topic)" in line for line in lines)
    assert len(load_map(tmp_path / "jpeg.epg")) > 0


def test_a_full_backlog_drops_the_oldest(tmp_path: Path, domain: int) -> None:
    from epg.ros2.pairing import Paired

    config = Ros2Config("b", live_dir=tmp_path, domain=domain, backlog=3,
                        create={"semantic": "none", "localization": "color-histogram"})
    participant = Participant(config)
    try:
        frames = [Paired(k, None, None, np.eye(4), "cam") for k in range(5)]
        participant._enqueue(frames[:2])
        participant._enqueue(frames[2:])
        assert [p.stamp_ns for p in participant._ready] == [2, 3, 4]
        assert participant.counters.backlog_dropped == 2 and participant.drops.counts["backlog"] == 2
    finally:
        participant.close()
