"""`epg ros2`: epg as a ROS 2 participant. Inputs from the bus go into a live map, answers go
back onto the bus (docs/design.md, "ROS 2 participant").

In: a colour image (Image rgb8/bgr8/mono8 or CompressedImage jpeg/png), an optional depth
image (16UC1 mm, 32FC1 m), CameraInfo, /tf and /tf_static. Topics are chosen as a bag's are
(`epg.data.rosbag.choose_topics`: the flags, else the only candidates, said aloud); colour and
depth are paired by stamp (`Pairer`), posed from tf in the fixed frame, decoded with the bag
decoders, rectified with the CameraInfo's model and fed to the live map (`MapSink`).

Out: `/epg/query` (String) is answered on `/epg/status` (the JSON `POST /api/navigate` gives)
and, when the map holds the target, on `/epg/goal` (PoseStamped) and `/epg/path` (Path from
the robot's latest pose); the latest frames' bundle re-localization goes to `/epg/pose`
(PoseWithCovarianceStamped) when its verdict is known; the graph goes to `/epg/graph`
(MarkerArray: nodes and edges in the fixed frame).

Faults: bad messages are dropped and counted (`Drops`), the backlog of paired frames is
bounded (the oldest are dropped), a publisher that leaves and comes back is matched again by
DDS itself (readers stay), and `close()` folds what was fed into the map.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.options import ReaderOptions
from epg.data.rosbag import (
    COLOUR_ENCODINGS,
    COMPRESSED,
    COMPRESSED_FORMATS,
    DEPTH_ENCODINGS,
    IMAGE,
    TopicChoice,
    choose_topics,
    decode_colour,
    decode_depth,
)
from epg.data.undistort import CameraModel
from epg.errors import DatasetError, EpgError
from epg.geometry.poses import pose_yaw_pitch
from epg.ros2 import messages as m
from epg.ros2.bus import Bus, publications, take
from epg.ros2.pairing import (
    ANSWER,
    BACKLOG,
    BUS,
    CAMERA,
    ENCODING,
    FAILED,
    REFUSED,
    SIZE,
    UNDECODABLE,
    UNPAIRED,
    Drops,
    Paired,
    Pairer,
)
from epg.ros2.qos import default_qos, latched_qos, sensor_qos, static_qos
from epg.ros2.settings import OutTopics as OutTopics
from epg.ros2.settings import Ros2Config
from epg.ros2.sink import BUNDLE_MIN, LocalSink, MapSink, RemoteSink
from epg.tasks.live import LiveBusyError, LiveFrame

BATCH = 8
READ_DEPTH = 30
"""Samples a sensor reader holds between takes: a second at 30 Hz, so that a stall of the
taking loop loses nothing while memory stays bounded."""


@dataclass
class Counters:
    """What the participant did (printed on exit; tests and the benchmark read it)."""

    received: int = 0
    paired: int = 0
    fed: int = 0
    refused: int = 0
    backlog_dropped: int = 0
    queries: int = 0
    goals: int = 0
    poses: int = 0
    graphs: int = 0

    def to_json(self) -> dict[str, int]:
        return dict(self.__dict__)


class BusTopics:
    """The topics on the bus as `choose_topics` reads a bag: types from discovery, one sample
    of each image topic (its encoding decides colour or depth)."""

    def __init__(self, bus: Bus, seconds: float) -> None:
        self.path = BUS
        self.types = {t: s.type for t, s in publications(bus, seconds).items()}
        self.samples: dict[str, Any] = {}
        kinds = {IMAGE: m.Image, COMPRESSED: m.CompressedImage}
        readers = {
            t: (bus.reader(t, kinds[k], sensor_qos(READ_DEPTH)), kinds[k])
            for t, k in self.types.items()
            if k in kinds
        }
        deadline = time.monotonic() + seconds
        while readers and len(self.samples) < len(readers) and time.monotonic() < deadline:
            for topic, (reader, kind) in readers.items():
                got, _ = take(reader, kind, 1)
                if got and topic not in self.samples:
                    self.samples[topic] = got[0]
            time.sleep(0.02)

    def topics_of(self, *msgtypes: str) -> list[str]:
        return sorted(t for t, k in self.types.items() if k in msgtypes)

    def first(self, topic: str) -> Any:
        return self.samples.get(topic)

    def decode(self, topic: str, raw: Any) -> Any:
        return raw


def choose_bus_topics(
    bus: Bus, options: ReaderOptions, timeout_s: float, log: Callable[[str], None]
) -> TopicChoice:
    """The input topics, as for a bag; waits up to `timeout_s` for them to be published."""
    deadline = time.monotonic() + timeout_s
    last = ""
    while True:
        seen = BusTopics(bus, 1.0)
        try:
            return choose_topics(seen, options)
        except DatasetError as exc:
            if time.monotonic() >= deadline:
                raise EpgError(f"domain {bus.domain}: {exc}") from None
            if str(exc) != last:
                log(f"waiting for topics on domain {bus.domain}: {exc}")
                last = str(exc)


def image_problem(msg: Any, kind: str) -> tuple[str, str] | None:
    """Why an Image/CompressedImage message cannot be a colour or depth frame, from its fields
    (encoding, size, step), before any pixel is decoded, as (fault kind, reason); None when it can."""
    if isinstance(msg, m.CompressedImage):
        fmt = str(msg.format).lower()
        if fmt.strip() and not any(f in fmt for f in COMPRESSED_FORMATS):
            return ENCODING, f"unknown compressed format '{msg.format}'"
        return None if len(msg.data) else (SIZE, "empty compressed image")
    encoding = str(msg.encoding)
    known = COLOUR_ENCODINGS if kind == "colour" else tuple(DEPTH_ENCODINGS)
    if encoding not in known:
        return ENCODING, f"unknown {kind} encoding '{encoding}' (epg reads {', '.join(known)})"
    channels = {"mono8": 1, "rgba8": 4, "bgra8": 4}.get(encoding, 3) if kind == "colour" else 1
    item = 1 if kind == "colour" else (2 if encoding == "16UC1" else 4)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        return SIZE, f"image size {w}x{h}"
    if step < w * channels * item:
        return SIZE, f"step {step} is less than a row of {w} {encoding} pixels ({w * channels * item} bytes)"
    if len(msg.data) != h * step:
        return SIZE, f"{len(msg.data)} data bytes, not height x step = {h * step}"
    return None


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def ros_pose(T: NDArray[np.float64]) -> m.Pose:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(T, np.float64)[:3, :3]).as_quat()
    p = np.asarray(T, np.float64)[:3, 3]
    return m.Pose(
        m.Point(float(p[0]), float(p[1]), float(p[2])), m.Quaternion(float(x), float(y), float(z), float(w))
    )


def yaw_pose(position: list[float], yaw_deg: float | None) -> m.Pose:
    """A goal or waypoint pose: the position and a rotation about +z by the yaw (REP-103:
    world up is +z, yaw 0 along +x, counter-clockwise)."""
    half = math.radians(yaw_deg or 0.0) / 2
    x, y, z = (float(v) for v in position)
    return m.Pose(m.Point(x, y, z), m.Quaternion(0.0, 0.0, math.sin(half), math.cos(half)))


def covariance(confidence: float, cell_m: float) -> list[float]:
    """A 6x6 row-major covariance (x y z roll pitch yaw) from a bundle's agreement: the
    share of votes that agree (`confidence` in [0, 1]). Full agreement gives a tenth of a
    grid cell (sigma); none gives a whole cell and 45 degrees."""
    share = min(max(float(confidence), 0.0), 1.0)
    sigma_xyz = cell_m * (1.0 - 0.9 * share)
    sigma_rot = math.radians(45.0) * (1.0 - 0.9 * share)
    diag = [sigma_xyz**2] * 3 + [sigma_rot**2] * 3
    return [diag[i] if i == j else 0.0 for i in range(6) for j in range(6)]


def graph_markers(nodes: dict[str, Any], frame: str, stamp: m.Time) -> m.MarkerArray:
    """Nodes (a sphere list) and edges (a line list) of a `NodesAnswer`, in `frame`."""
    header = m.Header(stamp, frame)
    at = {int(n["node"]): m.Point(*(float(v) for v in n["position"])) for n in nodes.get("nodes", [])}
    points = list(at.values())
    lines = [
        p
        for e in nodes.get("edges", [])
        if int(e["a"]) in at and int(e["b"]) in at
        for p in (at[int(e["a"])], at[int(e["b"])])
    ]
    def marker(ns: str, ident: int, kind: int, size: float, rgba: tuple[float, ...], at: list[Any]) -> Any:
        scale = m.Vector3(size, size, size) if kind == m.SPHERE_LIST else m.Vector3(size, 0.0, 0.0)
        return m.Marker(header, ns, ident, kind, m.ADD, m.Pose(), scale, m.ColorRGBA(*rgba), points=m.seq(at))

    sphere = marker("epg_nodes", 0, m.SPHERE_LIST, 0.08, (0.1, 0.6, 1.0, 1.0), points)
    edges = marker("epg_edges", 1, m.LINE_LIST, 0.015, (0.8, 0.8, 0.8, 0.8), lines)
    return m.MarkerArray(m.seq([sphere, edges]))


class Participant:
    """One `epg ros2` run: join the bus, choose the input topics, then `run(stop)` until the
    event is set; `close()` leaves the bus and folds the live map."""

    def __init__(self, config: Ros2Config, log: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.log = log or (lambda _m: None)
        self.drops = Drops(self.log)
        self.counters = Counters()
        self.sink: MapSink = (
            LocalSink(config.live_dir, config.map, self.log, **config.create)
            if config.live_dir is not None
            else RemoteSink(str(config.url), config.map, self.log, config.token, **config.create)
        )
        self.bus = Bus(config.domain)
        self._lock = threading.Lock()
        self._ready: deque[Paired] = deque()
        self._have_frames = threading.Condition(self._lock)
        self._recent: deque[LiveFrame] = deque(maxlen=max(config.bundle, BUNDLE_MIN))
        self._fresh = 0
        self.latest_pose: NDArray[np.float64] | None = None
        self.camera: CameraModel | None = None
        self.choice: TopicChoice | None = None
        self.pairer: Pairer | None = None
        self._writers: dict[str, Any] = {}
        self._open_readers: dict[str, tuple[Any, Any, str]] = {}
        self._asked = threading.Event()
        self._thread: threading.Thread | None = None
        self.failure: Exception | None = None
        self.feed_delays: deque[float] = deque(maxlen=2000)
        """Seconds from taking a colour image off the bus to the map's acknowledgement."""
        self.answer_times: deque[float] = deque(maxlen=1000)
        """Seconds from taking a /epg/query to publishing its answer."""

    # --- set-up --------------------------------------------------------------------------------
    def choose(self) -> TopicChoice:
        """The input topics (as for a bag: flags, else the only candidates), said aloud."""
        choice = choose_bus_topics(self.bus, self.config.options, self.config.topics_timeout_s, self.log)
        self.log("reading " + "; ".join(choice.decided))
        self.choice = choice
        options = self.config.options
        self.pairer = Pairer(
            options.fixed_frame,
            self.config.frame,
            options.camera_frame_is_body,
            choice.depth is not None,
            options.depth_tolerance_s,
            self.config.wait_s,
        )
        return choice

    def _open(self) -> dict[str, tuple[Any, Any, str]]:
        choice = self.choice or self.choose()
        colour_kind = m.CompressedImage if choice.image_type == COMPRESSED else m.Image
        readers: dict[str, tuple[Any, Any, str]] = {
            "colour": (
                self.bus.reader(choice.image, colour_kind, sensor_qos(READ_DEPTH)),
                colour_kind,
                choice.image,
            ),
            "camera_info": (
                self.bus.reader(choice.camera_info, m.CameraInfo, sensor_qos(READ_DEPTH)),
                m.CameraInfo,
                choice.camera_info,
            ),
            "tf": (
                self.bus.reader(self.config.tf, m.TFMessage, sensor_qos(100)),
                m.TFMessage,
                self.config.tf,
            ),
            "tf_static": (
                self.bus.reader(self.config.tf_static, m.TFMessage, static_qos()),
                m.TFMessage,
                self.config.tf_static,
            ),
            "query": (
                self.bus.reader(self.config.out.query, m.String, default_qos()),
                m.String,
                self.config.out.query,
            ),
        }
        if choice.depth is not None:
            readers["depth"] = (
                self.bus.reader(choice.depth, m.Image, sensor_qos(READ_DEPTH)),
                m.Image,
                choice.depth,
            )
        out = self.config.out
        self._writers = {
            "goal": self.bus.writer(out.goal, m.PoseStamped, default_qos()),
            "path": self.bus.writer(out.path, m.Path, default_qos()),
            "status": self.bus.writer(out.status, m.String, default_qos()),
            "pose": self.bus.writer(out.pose, m.PoseWithCovarianceStamped, default_qos()),
            "graph": self.bus.writer(out.graph, m.MarkerArray, latched_qos()),
        }
        return readers

    # --- the loop ------------------------------------------------------------------------------
    def start(self, stop: threading.Event) -> threading.Thread:
        """Choose the topics (unless chosen) and `run` on a thread of its own until `stop`, so
        that the caller's thread only waits: a signal's exception (Ctrl-C, SIGTERM) then never
        lands inside a DDS call, which Cyclone's C code does not survive. A failure (no topics
        in time) is kept in `failure` and ends the thread."""

        def work() -> None:
            try:
                if self.choice is None:
                    self.choose()
                self.log(f"on domain {self.bus.domain}: answering {self.config.out.query}; Ctrl-C stops")
                self.run(stop)
            except Exception as exc:  # handed to the caller's thread
                self.failure = exc
            finally:
                stop.set()

        self._thread = threading.Thread(target=work, name="epg-ros2-bus", daemon=True)
        self._thread.start()
        return self._thread

    def join(self, timeout_s: float = 60.0) -> None:
        """Wait for the thread `start` began (after `stop` is set)."""
        if self._thread is not None:
            self._thread.join(timeout_s)

    def run(self, stop: threading.Event, report_every_s: float = 10.0) -> None:
        """Read the bus, feed the map and answer, until `stop` is set."""
        readers = self._open()
        self._open_readers = readers
        queries: deque[tuple[str, float]] = deque(maxlen=32)
        threads = [
            threading.Thread(target=self._feed, args=(stop,), name="epg-ros2-feed", daemon=True),
            threading.Thread(target=self._answer, args=(stop, queries), name="epg-ros2-answer", daemon=True),
            threading.Thread(target=self._publish, args=(stop,), name="epg-ros2-publish", daemon=True),
        ]
        for t in threads:
            t.start()
        next_report = time.monotonic() + report_every_s
        try:
            while not stop.is_set():
                busy = self._poll(readers, queries)
                if time.monotonic() >= next_report:
                    self.log(self.summary())
                    next_report += report_every_s
                if not busy:
                    stop.wait(0.005)
        finally:
            stop.set()
            with self._have_frames:
                self._have_frames.notify_all()
            for t in threads:
                t.join(timeout=30.0)
            self.drops.flush(force=True)

    def _poll(self, readers: dict[str, tuple[Any, Any, str]], queries: deque[tuple[str, float]]) -> bool:
        """Take what every reader holds; True when something came."""
        assert self.pairer is not None
        busy = False
        for kind, (reader, msgtype, topic) in readers.items():
            got, bad = take(reader, msgtype)
            for why in bad:
                self.drops.add(UNDECODABLE, f"{topic}: {why}")
            busy |= bool(got or bad)
            for msg in got:
                self._take(kind, msg, topic, queries)
        released = self.pairer.release(self.drops)
        if released:
            self._enqueue(released)
        return busy or bool(released)

    def _take(self, kind: str, msg: Any, topic: str, queries: deque[tuple[str, float]]) -> None:
        assert self.pairer is not None
        if kind in ("colour", "depth"):
            self.counters.received += kind == "colour"
            problem = image_problem(msg, kind)
            if problem is not None:
                self.drops.add(problem[0], f"{topic}: {problem[1]}")
            elif kind == "colour":
                self.pairer.add_colour(stamp_ns(msg), msg, self.drops)
            else:
                self.pairer.add_depth(stamp_ns(msg), msg, self.drops)
        elif kind == "camera_info":
            self._camera_info(msg, topic)
        elif kind in ("tf", "tf_static"):
            self.pairer.tf.add(msg, kind == "tf_static", self.drops)
        else:
            queries.append((str(msg.data), time.perf_counter()))
            self._asked.set()

    def _camera_info(self, msg: Any, topic: str) -> None:
        size = (int(msg.width), int(msg.height))
        if (
            self.camera is not None
            and self.camera.intrinsics.width == size[0]
            and self.camera.intrinsics.height == size[1]
        ):
            return
        try:
            assert self.choice is not None
            self.camera = CameraModel.from_camera_info(msg, topic, self.choice.image, size, BUS)  # type: ignore[arg-type]
            self.log(f"camera from {topic}: {self.camera.describe()}")
        except (DatasetError, ValueError) as exc:
            self.drops.add(CAMERA, str(exc))

    def _enqueue(self, frames: list[Paired]) -> None:
        with self._have_frames:
            self.counters.paired += len(frames)
            self._ready.extend(frames)
            over = len(self._ready) - self.config.backlog
            if over > 0:
                for _ in range(over):
                    self._ready.popleft()
                self.counters.backlog_dropped += over
                self.drops.add(BACKLOG, f"the map is {over} frames behind: oldest dropped", over)
            self._have_frames.notify_all()

    # --- feeding -------------------------------------------------------------------------------
    def _feed(self, stop: threading.Event) -> None:
        while not stop.is_set():
            with self._have_frames:
                while not self._ready and not stop.is_set():
                    self._have_frames.wait(0.1)
                batch = [self._ready.popleft() for _ in range(min(BATCH, len(self._ready)))]
            try:
                decoded = [(p.taken, self._live_frame(p)) for p in batch]
                frames = [f for _, f in decoded if f is not None]
                if frames:
                    self._send(frames, stop, [t for t, f in decoded if f is not None])
            except Exception as exc:  # a bug here must cost these frames, not the feeding
                self.drops.add(FAILED, f"{len(batch)} frames: {type(exc).__name__}: {exc}", len(batch))

    def _send(self, frames: list[LiveFrame], stop: threading.Event, taken: list[float]) -> None:
        while not stop.is_set():
            try:
                answers = self.sink.add(frames)
                break
            except LiveBusyError as exc:
                stop.wait(min(exc.retry_after_s, 1.0))
            except EpgError as exc:
                answers = [str(exc)]
                break
        else:
            return
        now = time.monotonic()
        for frame, why, since in zip(frames, answers, taken):
            if why is None:
                self.feed_delays.append(now - since)
                self.counters.fed += 1
                self.latest_pose = np.asarray(frame.pose, np.float64)
                self._recent.append(frame)
                self._fresh += 1
            else:
                self.counters.refused += 1
                self.drops.add(REFUSED, why)

    def _live_frame(self, paired: Paired) -> LiveFrame | None:
        """The decoded, rectified frame of a pair; None (dropped and counted) when it cannot be."""
        camera = self.camera
        if camera is None:
            self.drops.add(UNPAIRED, "no CameraInfo yet")
            return None
        assert self.choice is not None
        intr = camera.intrinsics
        try:
            colour = camera.rectify(
                decode_colour(self.choice.image_type, paired.colour, (intr.width, intr.height))
            )
            depth = None
            if paired.depth is not None:
                depth = camera.rectify(decode_depth(paired.depth), nearest_pixel=True)
        except (ValueError, EpgError) as exc:
            self.drops.add(UNDECODABLE, f"{self.choice.image}: {exc}")
            return None
        stamp = paired.stamp_ns * 1e-9
        return LiveFrame(
            colour,
            paired.pose,
            stamp,
            depth=depth,
            intrinsics=intr,
            frame_id=f"{self.choice.image}@{paired.stamp_ns // 1_000_000_000}."
            f"{paired.stamp_ns % 1_000_000_000:09d}",
        )

    # --- answers -------------------------------------------------------------------------------
    def _answer(self, stop: threading.Event, queries: deque[tuple[str, float]]) -> None:
        """Questions, as soon as they come (a robot waits on them)."""
        while not stop.is_set():
            if not queries:
                self._asked.wait(0.05)
                self._asked.clear()
                continue
            self._guarded("query", partial(self.answer_query, *queries.popleft()))

    def _publish(self, stop: threading.Event) -> None:
        """The pose and the graph when due, on a thread of their own: a re-localization (it
        encodes a bundle) never delays a question."""
        next_pose = time.monotonic() + self.config.locate_every_s
        next_graph = time.monotonic()
        shown = -1
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_pose:
                next_pose = now + self.config.locate_every_s
                self._guarded("pose", self.publish_pose)
            if now >= next_graph:
                next_graph = now + self.config.graph_every_s
                fed = self.counters.fed
                if fed != shown:
                    self._guarded("graph", self.publish_graph)
                    shown = fed
            stop.wait(0.05)

    def _guarded(self, what: str, work: Callable[[], Any]) -> None:
        """An answer that fails is a counted drop with its reason, never a dead thread."""
        try:
            work()
        except Exception as exc:
            self.drops.add(ANSWER, f"{what}: {type(exc).__name__}: {exc}")

    def _header(self) -> m.Header:
        frame = (
            (self.pairer.fixed if self.pairer is not None else None)
            or self.config.options.fixed_frame
            or "map"
        )
        return m.Header(m.Time.of_ns(time.time_ns()), frame)

    def answer_query(self, text: str, asked: float | None = None) -> dict[str, Any]:
        """Answer a question: the status always, the goal and the path when found."""
        self.counters.queries += 1
        pose = self.latest_pose
        start = [0.0, 0.0, 0.0] if pose is None else pose[:3, 3].tolist()
        yaw = None if pose is None else float(np.degrees(pose_yaw_pitch(pose, (0, 0, 1))[0][0]))
        try:
            answer = self.sink.navigate(text, start, yaw)
        except EpgError as exc:
            answer = {"error": str(exc)}
        header = self._header()
        goal = answer.get("goal")
        if answer.get("found") and goal is not None and answer.get("reachable", True):
            self._writers["goal"].write(
                m.PoseStamped(header, yaw_pose(goal["position"], goal.get("yaw_deg")))
            )
            waypoints = [
                m.PoseStamped(header, yaw_pose(w["position"], w.get("yaw_deg")))
                for w in answer.get("waypoints", [])
            ]
            self._writers["path"].write(m.Path(header, m.seq(waypoints)))
            self.counters.goals += 1
        self._writers["status"].write(m.String(json.dumps(answer)))
        if asked is not None:
            self.answer_times.append(time.perf_counter() - asked)
        return answer

    def publish_pose(self) -> dict[str, Any] | None:
        """Re-localize the latest frames as a bundle; publish the pose when the verdict is known."""
        recent = list(self._recent)
        if self._fresh < BUNDLE_MIN or len(recent) < BUNDLE_MIN or not self.status().get("nodes"):
            return None
        self._fresh = 0
        located = self.sink.locate(recent[-self.config.bundle :])
        if located.get("known") is not True:
            return located
        cell = self.sink.cell_m() or 0.5
        T_map_middle = np.asarray(located["pose"], np.float64)
        msg = m.PoseWithCovarianceStamped(
            self._header(),
            m.PoseWithCovariance(
                ros_pose(T_map_middle), m.seq(covariance(float(located.get("confidence", 0.0)), cell))
            ),
        )
        self._writers["pose"].write(msg)
        self.counters.poses += 1
        return located

    def publish_graph(self) -> None:
        nodes = self.sink.nodes()
        if "error" in nodes:
            raise EpgError(str(nodes["error"]))
        self._writers["graph"].write(
            graph_markers(nodes, self._header().frame_id, m.Time.of_ns(time.time_ns()))
        )
        self.counters.graphs += 1

    # --- state ---------------------------------------------------------------------------------
    def lost(self) -> int:
        """Samples DDS reports lost in transport (best effort) on the image topics."""
        total = 0
        for kind in ("colour", "depth"):
            if kind in self._open_readers:
                total += int(self._open_readers[kind][0].get_sample_lost_status().total_count)
        return total

    def status(self) -> dict[str, Any]:
        return self.sink.status()

    def summary(self) -> str:
        c = self.counters
        live = self.status()
        dropped = ", ".join(f"{k} {v}" for k, v in self.drops.to_json().items()) or "none"
        return (
            f"{c.received} frames received, {c.fed} fed, {live.get('nodes', '?')} nodes; "
            f"dropped: {dropped}; {c.queries} questions, {c.goals} goals, {c.poses} poses"
        )

    def close(self) -> None:
        """Leave the bus, then fold the live map (every visible node is in its journal)."""
        try:
            self.bus.close()
        finally:
            self.sink.close()
