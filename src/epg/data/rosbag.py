"""ROS 1 `.bag` and ROS 2 bags (sqlite3 `.db3`, `.mcap`) read with `rosbags`, no ROS needed.

A bag is a sequence of its colour image messages. Opening it reads, in one pass, only what the
pose pass needs: the header stamp and frame of each image (parsed from the first bytes of the
message, the pixels are not decoded), the stamps of the depth images, the tf tree (`/tf`,
`/tf_static`) or a pose topic, and one camera_info. Pixels are decoded when a frame is asked
for, by fetching that one message again (by topic and bag time).

Conventions (REP-103): `*_optical_frame` frames have OpenCV axes (x right, y down, z forward);
world up is +z of the fixed frame. Depth must be registered to the colour camera (same frame,
e.g. `aligned_depth_to_color`); `16UC1` is millimetres, `32FC1` metres.
"""

from __future__ import annotations

import struct
import threading
from collections import defaultdict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Any, ClassVar, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.data.common import ListedSequence
from epg.data.frame import Frame
from epg.data.options import TUM_OPTIONS, ReaderOptions
from epg.data.tftree import SampledPoses, TfError, TfTree
from epg.data.tum import nearest
from epg.data.undistort import CameraModel
from epg.errors import DatasetError, EpgError
from epg.io.images import decode_image_bytes

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "nav_msgs/msg/Odometry")
COLOUR_ENCODINGS = ("rgb8", "bgr8", "mono8", "rgba8", "bgra8")
DEPTH_ENCODINGS = {"16UC1": 0.001, "32FC1": 1.0}
"""Depth encodings and the scale from stored values to metres."""
COMPRESSED_FORMATS = ("jpeg", "jpg", "png")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
TF_MSGDEF = "geometry_msgs/TransformStamped[] transforms"
"""tf2_msgs/TFMessage, missing from rosbags' ROS 1 Noetic typestore."""
OPTICAL_IN_BODY = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0],
                            [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""T_body_optical: the optical frame (x right, y down, z forward) in a REP-103 body frame."""


def is_bag(path: str | Path) -> bool:
    """A ROS 1 bag file, a ROS 2 storage file, or a ROS 2 bag folder (with metadata.yaml)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in BAG_SUFFIXES


def bag_typestore(ros1: bool) -> Any:
    """The typestore for bags without embedded definitions (Noetic with TFMessage, or Humble)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(TF_MSGDEF, TF))
    return store


def _read_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errors: list[type[BaseException]] = [AnyReaderError, Reader1Error, Reader2Error, SerdeError,
                                         TypesysError, OSError, EOFError, struct.error, ValueError,
                                         IndexError, KeyError, AssertionError, UnicodeDecodeError]
    try:
        import apsw

        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        pass
    return tuple(errors)


@contextmanager
def reading(path: Path, what: str = "cannot read bag") -> Iterator[None]:
    """Turn whatever a damaged bag makes rosbags raise into one DatasetError line."""
    try:
        yield
    except DatasetError:
        raise
    except _read_errors() as exc:
        detail = " ".join(str(a) for a in exc.args) if exc.args else type(exc).__name__
        raise DatasetError(f"{what} ({type(exc).__name__}: {detail.strip() or 'truncated?'})",
                           path) from None


def header_stamp(raw: bytes | memoryview, ros2: bool) -> tuple[int, str]:
    """(stamp in ns, frame_id) of a message that starts with a std_msgs/Header, read from its
    first bytes so that an image's pixels are never deserialized for the pose pass."""
    if ros2:
        little = raw[1] in (1, 3)
        sec, nsec, size = struct.unpack_from("<iII" if little else ">iII", raw, 4)
        frame = bytes(raw[16:16 + max(size - 1, 0)])
    else:
        _, sec, nsec, size = struct.unpack_from("<IIII", raw, 0)
        frame = bytes(raw[16:16 + size])
    return sec * 1_000_000_000 + nsec, frame.decode("utf-8", errors="replace")


def stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Bag:
    """An open bag: topics, message iteration by topic, deserialization; errors are one line."""

    def __init__(self, path: str | Path) -> None:
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError("bag does not exist", self.path)
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise DatasetError("not a ROS 2 bag folder (no metadata.yaml)", self.path)
        self.ros1 = self.path.is_file() and self.path.suffix.lower() == ".bag"
        with reading(self.path):
            self.reader = AnyReader([self.path], default_typestore=bag_typestore(self.ros1))
            self.reader.open()
            self._register_missing_types()
            self.connections: dict[str, list[Any]] = defaultdict(list)
            for connection in self.reader.connections:
                self.connections[connection.topic].append(connection)
            self.types = {t: c[0].msgtype for t, c in self.connections.items()}
            self.counts = {t: int(sum(c.msgcount for c in cs)) for t, cs in self.connections.items()}
            self.start_ns, self.end_ns = (int(self.reader.start_time), int(self.reader.end_time)) \
                if self.reader.message_count else (0, 0)

    def _register_missing_types(self) -> None:
        """Types a bag uses without defining them, taken from the default typestore."""
        store = self.reader.typestore
        fallback = bag_typestore(self.ros1)
        missing = {c.msgtype for c in self.reader.connections if c.msgtype not in store.fielddefs}
        known = {t: fallback.fielddefs[t] for t in missing if t in fallback.fielddefs}
        if known:
            store.register(known)

    @property
    def storage(self) -> str:
        if self.ros1:
            return "rosbag1"
        files = [self.path] if self.path.is_file() else list(self.path.iterdir())
        return "rosbag2 mcap" if any(f.suffix == ".mcap" for f in files) else "rosbag2 sqlite3"

    def close(self) -> None:
        if self.reader.stack is not None:
            self.reader.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def topics_of(self, *msgtypes: str) -> list[str]:
        return sorted(t for t, m in self.types.items() if m in msgtypes)

    def messages(self, topics: Sequence[str], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, bag time ns, raw bytes) of `topics` in bag-time order."""
        connections = [c for t in topics for c in self.connections.get(t, [])]
        if not connections:
            return
        readers = self.reader.readers
        source = readers[0] if len(readers) == 1 else self.reader
        with reading(self.path):
            for connection, time_ns, raw in source.messages(connections, start, stop):
                yield connection.topic, time_ns, raw

    def first(self, topic: str) -> bytes | None:
        for _, _, raw in self.messages([topic]):
            return raw
        return None

    def message(self, topic: str, time_ns: int, ordinal: int) -> bytes:
        """The `ordinal`-th message of `topic` at bag time `time_ns`."""
        for k, (_, _, raw) in enumerate(self.messages([topic], time_ns, time_ns + 1)):
            if k == ordinal:
                return raw
        raise DatasetError(f"message of {topic} at bag time {time_ns} ns is gone", self.path)

    def decode(self, topic: str, raw: bytes) -> Any:
        with reading(self.path, f"cannot deserialize a {topic} message"):
            return self.reader.deserialize(raw, self.types[topic])


# ---- pixels ---------------------------------------------------------------------------------

def image_kind(msgtype: str, msg: Any) -> tuple[str, str]:
    """('colour' | 'depth' | 'unsupported', encoding) of an Image or CompressedImage message."""
    if msgtype == COMPRESSED:
        fmt = str(msg.format)
        low = fmt.lower()
        if "compresseddepth" in low:
            return "depth", fmt
        if not low.strip() or any(f in low for f in COMPRESSED_FORMATS):
            return "colour", fmt or "compressed"
        return "unsupported", fmt
    encoding = str(msg.encoding)
    if encoding in COLOUR_ENCODINGS:
        return "colour", encoding
    if encoding in DEPTH_ENCODINGS:
        return "depth", encoding
    return ("depth" if encoding in ("mono16", "16SC1", "32FC2") else "unsupported"), encoding


def _rows(msg: Any, channels: int, dtype: Any) -> NDArray[Any]:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if step < w * channels * item or data.size < h * step:
        raise ValueError(f"image data of {data.size} bytes does not hold {h} rows of {step} bytes")
    rows = data[: h * step].reshape(h, step)[:, : w * channels * item]
    big = bool(msg.is_bigendian) and item > 1
    out = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if big else "<"))
    return out.reshape(h, w, channels).astype(dtype) if channels > 1 else out.reshape(h, w).astype(dtype)


def decode_colour(msgtype: str, msg: Any, size: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    """RGB uint8 [H, W, 3] of a colour Image or CompressedImage message; `size`: the (width,
    height) the camera_info gives, which the decoded image must have. A CompressedImage's pixel
    count is read from its header before it is decoded (`decode_image_bytes`)."""
    if msgtype == COMPRESSED:
        try:
            bgr = decode_image_bytes(np.frombuffer(memoryview(msg.data), np.uint8), cv2.IMREAD_COLOR,
                                     f"the {msg.format or 'compressed'} image data")
        except EpgError as exc:
            raise ValueError(str(exc)) from None
        image = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    else:
        encoding = str(msg.encoding)
        if encoding == "mono8":
            image = np.repeat(_rows(msg, 1, np.uint8)[:, :, None], 3, axis=2)
        else:
            channels = 4 if encoding in ("rgba8", "bgra8") else 3
            pixels = _rows(msg, channels, np.uint8)[:, :, :3]
            image = np.ascontiguousarray(pixels[:, :, ::-1] if encoding.startswith("bgr") else pixels)
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        raise ValueError(f"the image is {image.shape[1]}x{image.shape[0]} pixels, but the camera_info "
                         f"is for {size[0]}x{size[1]}")
    return image


def decode_depth(msg: Any) -> NDArray[np.float32]:
    """Depth in metres [H, W] float32, NaN where invalid (0, NaN, inf)."""
    encoding = str(msg.encoding)
    raw = _rows(msg, 1, np.uint16 if encoding == "16UC1" else np.float32)
    depth = raw.astype(np.float32) * np.float32(DEPTH_ENCODINGS[encoding])
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth


# ---- camera ---------------------------------------------------------------------------------

def bag_camera(bag: Bag, image_topic: str, info_topic: str, first_image: bytes) -> CameraModel:
    """The camera of `image_topic` from the first `info_topic` message; the image size comes
    from the message fields, so that no pixels are decoded (a CompressedImage is decoded once
    only when its camera_info has no size)."""
    raw = bag.first(info_topic)
    if raw is None:
        raise DatasetError(f"camera_info topic {info_topic} has no messages", bag.path)
    info = bag.decode(info_topic, raw)
    image_type = bag.types[image_topic]
    first = bag.decode(image_topic, first_image)
    if image_type == IMAGE:
        size = (int(first.width), int(first.height))
    elif int(info.width) and int(info.height):
        size = (int(info.width), int(info.height))
    else:
        with reading(bag.path, f"cannot decode the first image of {image_topic}"):
            h, w = decode_colour(image_type, first).shape[:2]
        size = (w, h)
    return CameraModel.from_camera_info(info, info_topic, image_topic, size, bag.path)


# ---- topic choice ---------------------------------------------------------------------------

def _stream(topic: str) -> str:
    """The raw topic an image_transport topic republishes (`X/compressed` -> `X`)."""
    for suffix in ("/compressed", "/compressedDepth"):
        if topic.endswith(suffix):
            return topic[: -len(suffix)]
    return topic


class TopicSource(Protocol):
    """What topic choice reads: a bag, or the topics seen on a live bus (`epg.ros2`)."""

    types: dict[str, str]

    @property
    def path(self) -> str | Path: ...

    def topics_of(self, *msgtypes: str) -> list[str]: ...

    def first(self, topic: str) -> Any: ...

    def decode(self, topic: str, raw: Any) -> Any: ...


@dataclass
class TopicChoice:
    """The topics a build reads and the encodings of the image topics."""

    image: str
    image_type: str
    image_encoding: str
    camera_info: str
    depth: str | None = None
    depth_encoding: str | None = None
    decided: list[str] = field(default_factory=list)
    """How each was chosen, for the user ("only colour topic", "--image-topic")."""


def classify_images(bag: TopicSource) -> dict[str, tuple[str, str]]:
    """Topic -> (kind, encoding) of every image topic, from its first message."""
    kinds = {}
    for topic in bag.topics_of(IMAGE, COMPRESSED):
        raw = bag.first(topic)
        if raw is None:
            continue
        kinds[topic] = image_kind(bag.types[topic], bag.decode(topic, raw))
    return kinds


def _prefer_raw(topics: list[str]) -> list[str]:
    """A compressed republication of a listed raw topic is the same stream: keep the raw one."""
    return [t for t in topics if not (_stream(t) != t and _stream(t) in topics)]


def _listing(candidates: dict[str, tuple[str, str]], topics: list[str]) -> str:
    return ", ".join(f"{t} ({candidates[t][1]})" for t in topics)


def choose_topics(bag: TopicSource, options: ReaderOptions) -> TopicChoice:
    """The colour, camera_info and depth topics: the flags, else the only candidates."""
    kinds = classify_images(bag)
    colour = _prefer_raw([t for t, (k, _) in kinds.items() if k in ("colour", "unsupported")])
    depth = _prefer_raw([t for t, (k, _) in kinds.items() if k == "depth"])
    decided: list[str] = []
    image, encoding = _choose_colour(bag, options, kinds, colour, depth, decided)
    depth_topic, depth_encoding = _choose_depth(bag, options, kinds, depth, decided)
    info = _choose_camera_info(bag, options, image, decided)
    return TopicChoice(image, bag.types[image], encoding, info, depth_topic, depth_encoding, decided)


def _choose_colour(bag: TopicSource, options: ReaderOptions, kinds: dict[str, tuple[str, str]],
                   colour: list[str], depth: list[str], decided: list[str]) -> tuple[str, str]:
    """The colour topic (`--image-topic`, else the only colour candidate) and its encoding,
    refused unless epg decodes it; how it was chosen goes to `decided`."""
    path = bag.path
    if options.image_topic is not None:
        image = options.image_topic
        if image not in bag.types:
            raise DatasetError(f"--image-topic {image} is not in the bag (image topics: "
                               f"{_listing(kinds, sorted(kinds)) or 'none'})", path)
        if image not in kinds:
            raise DatasetError(f"--image-topic {image} is a {bag.types[image]} topic with no "
                               "messages or not an Image/CompressedImage", path)
        decided.append(f"image {image} (--image-topic)")
    elif not colour:
        found = f" (depth only: {_listing(kinds, depth)})" if depth else ""
        raise DatasetError(f"no colour image topic (sensor_msgs/Image or CompressedImage){found}",
                           path)
    elif len(colour) > 1:
        raise DatasetError(f"{len(colour)} colour image topics: {_listing(kinds, colour)}; "
                           "pass --image-topic", path)
    else:
        image = colour[0]
        decided.append(f"image {image} (the only colour topic)")
    kind, encoding = kinds[image]
    if kind != "colour":
        supported = ", ".join(COLOUR_ENCODINGS) + "; CompressedImage " + "/".join(COMPRESSED_FORMATS[::2])
        raise DatasetError(f"image topic {image} has encoding '{encoding}', which epg does not "
                           f"support for colour (supported: {supported})", path)
    return image, encoding


def _choose_depth(bag: TopicSource, options: ReaderOptions, kinds: dict[str, tuple[str, str]],
                  depth: list[str], decided: list[str]) -> tuple[str | None, str | None]:
    """The depth topic (`--depth-topic`, 'none', else the only depth candidate or none) and its
    encoding, refused unless epg reads it; how it was chosen goes to `decided`."""
    path = bag.path
    depth_topic: str | None = None
    if options.depth_topic is not None:
        if options.depth_topic != "none":
            depth_topic = options.depth_topic
            if depth_topic not in kinds:
                raise DatasetError(f"--depth-topic {depth_topic} is not an image topic of the bag "
                                   f"(depth topics: {_listing(kinds, depth) or 'none'})", path)
            decided.append(f"depth {depth_topic} (--depth-topic)")
        else:
            decided.append("no depth (--depth-topic none)")
    elif len(depth) > 1:
        raise DatasetError(f"{len(depth)} depth image topics: {_listing(kinds, depth)}; "
                           "pass --depth-topic (or --depth-topic none)", path)
    elif depth:
        depth_topic = depth[0]
        decided.append(f"depth {depth_topic} (the only depth topic)")
    if depth_topic is None:
        return None, None
    depth_encoding = kinds[depth_topic][1]
    if bag.types[depth_topic] != IMAGE or depth_encoding not in DEPTH_ENCODINGS:
        raise DatasetError(f"depth topic {depth_topic} has encoding '{depth_encoding}', which "
                           f"epg does not support (supported: sensor_msgs/Image "
                           f"{', '.join(DEPTH_ENCODINGS)}); or pass --depth-topic none", path)
    return depth_topic, depth_encoding


def _choose_camera_info(bag: TopicSource, options: ReaderOptions, image: str, decided: list[str]) -> str:
    """The CameraInfo topic of `image`: `--camera-info-topic`, else the one beside the image's
    stream, else the only one; how it was chosen goes to `decided`."""
    path = bag.path
    infos = bag.topics_of(CAMERA_INFO)
    sibling = _stream(image).rsplit("/", 1)[0] + "/camera_info"
    if options.camera_info_topic is not None:
        info = options.camera_info_topic
        if info not in infos:
            raise DatasetError(f"--camera-info-topic {info} is not a CameraInfo topic of the bag "
                               f"(CameraInfo topics: {', '.join(infos) or 'none'})", path)
        decided.append(f"camera_info {info} (--camera-info-topic)")
    elif not infos:
        raise DatasetError("no camera_info topic (sensor_msgs/CameraInfo): the intrinsics of "
                           f"{image} are unknown", path)
    elif sibling in infos:
        info = sibling
        decided.append(f"camera_info {info} (beside {image})")
    elif len(infos) > 1:
        raise DatasetError(f"{len(infos)} camera_info topics: {', '.join(infos)}; "
                           "pass --camera-info-topic", path)
    else:
        info = infos[0]
        decided.append(f"camera_info {info} (the only one)")
    return info


# ---- the sequence ---------------------------------------------------------------------------

@dataclass
class _Scan:
    """What one pass over the bag collects."""

    image_stamps: list[int] = field(default_factory=list)
    image_frames: list[str] = field(default_factory=list)
    image_refs: list[tuple[int, int]] = field(default_factory=list)
    depth_stamps: list[int] = field(default_factory=list)
    depth_frames: set[str] = field(default_factory=set)
    depth_refs: list[tuple[int, int]] = field(default_factory=list)
    tf_static: list[tuple[str, str, list[float]]] = field(default_factory=list)
    tf_dynamic: list[tuple[float, str, str, list[float]]] = field(default_factory=list)
    tf_blocks: list[TfBlock] = field(default_factory=list)
    pose_stamps: list[float] = field(default_factory=list)
    pose_values: list[list[float]] = field(default_factory=list)
    pose_frames: set[str] = field(default_factory=set)
    pose_child: set[str] = field(default_factory=set)


def transform_values(t: Any) -> list[float]:
    """[tx ty tz qx qy qz qw] of a geometry_msgs/Transform (a bag's or the bus's)."""
    return [t.translation.x, t.translation.y, t.translation.z,
            t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]


def _pose_values(msg: Any) -> list[float]:
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    return [pose.position.x, pose.position.y, pose.position.z,
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]


def _parse_tf(raw: bytes | memoryview, ros2: bool,
              ) -> tuple[list[tuple[int, str, str, tuple[float, ...]]], list[int]]:
    """The transforms of a TFMessage and the byte offset (in `raw`) of each one's 7 doubles."""
    if ros2:
        if len(raw) < 8 or raw[0] != 0 or raw[1] not in (0, 1):
            raise ValueError("not CDR")
        e, base = ("<" if raw[1] else ">"), 4
    else:
        e, base = "<", 0
    data = memoryview(raw)[base:]
    step4, step8 = (4, 8) if ros2 else (1, 1)
    out, offsets = [], []
    (count,), pos = struct.unpack_from(e + "I", data, 0), 4
    for _ in range(count):
        pos += -pos % step4
        if ros2:
            sec, nsec, size = struct.unpack_from(e + "iII", data, pos)
            pos += 12
            parent = bytes(data[pos:pos + size - 1])
        else:
            _, sec, nsec, size = struct.unpack_from(e + "IIII", data, pos)
            pos += 16
            parent = bytes(data[pos:pos + size])
        pos += size
        pos += -pos % step4
        (size,) = struct.unpack_from(e + "I", data, pos)
        pos += 4
        child = bytes(data[pos:pos + size - 1 if ros2 else pos + size])
        pos += size
        pos += -pos % step8
        values = struct.unpack_from(e + "7d", data, pos)
        offsets.append(base + pos)
        pos += 56
        out.append((sec * 1_000_000_000 + nsec, parent.decode(), child.decode(), values))
    if len(data) - pos > (3 if ros2 else 0):
        raise ValueError("trailing bytes")
    return out, offsets


def parse_tf(raw: bytes | memoryview, ros2: bool) -> list[tuple[int, str, str, tuple[float, ...]]]:
    """(stamp ns, parent, child, (tx ty tz qx qy qz qw)) of each transform of a TFMessage.

    The fixed wire layout of tf2_msgs/TFMessage (ROS 1, or CDR with its alignment) read with
    struct: rosbags' generic deserializer builds seven objects per transform, which made tf the
    slowest part of opening a bag (about 100 us a message). Anything unexpected raises
    ValueError or struct.error; callers then fall back to rosbags.
    """
    return _parse_tf(raw, ros2)[0]


TfBlock = tuple[str, str, NDArray[np.float64], NDArray[np.float64]]
"""(parent, child, stamps [n] s, values [n, 7]) of one link's samples."""


def parse_tf_batch(raws: Sequence[bytes], ros2: bool) -> tuple[list[TfBlock], list[bytes]]:
    """Single-transform TFMessages that share a layout (same publisher: same length and frame
    names; only the stamp, ROS 1's seq and the values differ) parsed at once as arrays; the
    messages that do not fit are returned for `parse_tf`."""
    by_size: dict[int, list[bytes]] = defaultdict(list)
    for raw in raws:
        by_size[len(raw)].append(bytes(raw))
    blocks: list[TfBlock] = []
    rest: list[bytes] = []
    for size, group in by_size.items():
        try:
            transforms, offsets = _parse_tf(group[0], ros2)
        except (ValueError, struct.error, UnicodeDecodeError):
            rest += group
            continue
        if len(transforms) != 1 or len(group) < 2:
            rest += group
            continue
        e = "<" if not ros2 or group[0][1] else ">"
        buf = np.frombuffer(b"".join(group), np.uint8).reshape(len(group), size)
        at = offsets[0]
        varying = np.zeros(size, bool)
        varying[8:16] = True
        varying[at:at + 56] = True
        if not ros2:
            varying[4:8] = True
        same = (buf[:, ~varying] == buf[0, ~varying]).all(axis=1)
        rows = buf[same]
        sec = rows[:, 8:12].copy().view(e + ("i4" if ros2 else "u4"))[:, 0].astype(np.int64)
        nsec = rows[:, 12:16].copy().view(e + "u4")[:, 0].astype(np.int64)
        values = rows[:, at:at + 56].copy().view(e + "f8").astype(np.float64).reshape(-1, 7)
        _, parent, child, _ = transforms[0]
        blocks.append((parent.lstrip("/"), child.lstrip("/"),
                       (sec * 1_000_000_000 + nsec).astype(np.float64) * 1e-9, values))
        rest += [g for g, ok in zip(group, same) if not ok]
    return blocks, rest


def _add_tf(bag: Bag, scan: _Scan, topic: str, raws: Sequence[bytes]) -> None:
    """The transforms of a tf topic's messages (`*tf_static` topics give static links)."""
    static = topic.endswith("tf_static")
    blocks, rest = ([], list(raws)) if static else parse_tf_batch(raws, not bag.ros1)
    scan.tf_blocks += blocks
    for raw in rest:
        try:
            transforms = parse_tf(raw, not bag.ros1)
        except (ValueError, struct.error, UnicodeDecodeError):
            transforms = [(stamp_ns(t.header.stamp), t.header.frame_id, t.child_frame_id,
                           tuple(transform_values(t.transform)))
                          for t in bag.decode(topic, raw).transforms]
        for stamp, parent, child, values in transforms:
            parent, child = parent.lstrip("/"), child.lstrip("/")
            if static:
                scan.tf_static.append((parent, child, list(values)))
            else:
                scan.tf_dynamic.append((stamp * 1e-9, parent, child, list(values)))


def _tf_tree(scan: _Scan) -> TfTree:
    return TfTree.from_transforms(scan.tf_static, scan.tf_dynamic, scan.tf_blocks)


def fixed_frame_of(tree: TfTree, frame: str, fixed: str | None, path: str | Path) -> str:
    """The world frame of images in `frame`: `fixed` (--fixed-frame), else `map`, else `odom`,
    else the root of the frame's tree (REP-105), refused when it never connects."""
    if fixed is not None:
        return fixed.lstrip("/")
    if frame not in tree.frames:
        known = ", ".join(tree.frames) or "none"
        raise TfError(f"image frame '{frame}' is not in the tf tree (frames: {known})", path)
    for candidate in ("map", "odom"):
        if candidate in tree.frames:
            if not tree.connects(candidate, frame):
                raise TfError(f"tf frames '{candidate}' and '{frame}' never connect (roots "
                              f"'{tree.root(candidate)}' and '{tree.root(frame)}'); pass "
                              "--fixed-frame", path)
            return candidate
    return tree.root(frame)


class RosbagSequence(ListedSequence):
    """The colour frames of a ROS 1 or ROS 2 bag, posed from tf or a pose topic.

    `root` is a `.bag`, `.mcap` or `.db3` file or a ROS 2 bag folder. Topics, frames and the
    depth tolerance come from `options` (`ReaderOptions`); what was chosen, and how, is in
    `notes`. A frame's `frame_id` is `TOPIC@SEC.NANOSEC` (its header stamp); its timestamp is
    the header stamp in seconds. Frames whose pose the tf tree cannot give at their stamp are
    skipped and recorded in `skipped`.
    """

    format_name: ClassVar[str] = "rosbag"
    nominal_rate_hz: ClassVar[float | None] = None
    takes_options: ClassVar[bool] = True
    option_names: ClassVar[frozenset[str]] = frozenset(f.name for f in fields(ReaderOptions)) - TUM_OPTIONS

    def __init__(self, root: str | Path, options: ReaderOptions | None = None) -> None:
        super().__init__(root)
        self.options = options or ReaderOptions()
        self._lock = threading.Lock()
        self._bag: Bag | None = None
        with Bag(self.root) as bag:
            self.storage = bag.storage
            self.topics = choose_topics(bag, self.options)
            self.notes += self.topics.decided
            scan = self._scan(bag)
            self._setup_camera(bag, scan)
            self._setup_frames(bag, scan)

    # -- the pass over the bag

    def _pose_topic(self, bag: Bag) -> str | None:
        if self.options.pose_topic is not None:
            topic = self.options.pose_topic
            if bag.types.get(topic) not in POSE_TYPES:
                have = ", ".join(bag.topics_of(*POSE_TYPES)) or "none"
                raise DatasetError(f"--pose-topic {topic} is not a PoseStamped, "
                                   f"PoseWithCovarianceStamped or Odometry topic (pose topics: "
                                   f"{have})", bag.path)
            self.notes.append(f"poses from {topic} (--pose-topic)")
            return topic
        candidates = bag.topics_of(*POSE_TYPES)
        moving = [t for t in bag.topics_of(TF) if not t.endswith("tf_static") and bag.counts[t]]
        if moving or (bag.topics_of(TF) and not candidates):
            return None
        if len(candidates) == 1:
            self.notes.append(f"poses from {candidates[0]} (no /tf; the only pose topic)")
            return candidates[0]
        if not candidates:
            raise DatasetError("no poses: the bag has no /tf and no PoseStamped, "
                               "PoseWithCovarianceStamped or Odometry topic", bag.path)
        raise DatasetError(f"no /tf and {len(candidates)} pose topics: {', '.join(candidates)}; "
                           "pass --pose-topic", bag.path)

    def _scan(self, bag: Bag) -> _Scan:
        scan = _Scan()
        choice = self.topics
        self.pose_topic = self._pose_topic(bag)
        tf_topics = bag.topics_of(TF)
        topics = [choice.image, *([choice.depth] if choice.depth else []), *tf_topics,
                  *([self.pose_topic] if self.pose_topic else [])]
        tf_set = set(tf_topics)
        ros2 = not bag.ros1
        seen: dict[tuple[str, int], int] = defaultdict(int)
        tf_raws: dict[str, list[bytes]] = defaultdict(list)
        for topic, time_ns, raw in bag.messages(topics):
            if topic == choice.image or topic == choice.depth:
                ordinal = seen[topic, time_ns]
                seen[topic, time_ns] = ordinal + 1
                with reading(bag.path, f"cannot read the header of a {topic} message"):
                    stamp, frame = header_stamp(raw, ros2)
                if topic == choice.image:
                    scan.image_stamps.append(stamp)
                    scan.image_frames.append(frame.lstrip("/"))
                    scan.image_refs.append((time_ns, ordinal))
                else:
                    scan.depth_stamps.append(stamp)
                    scan.depth_frames.add(frame.lstrip("/"))
                    scan.depth_refs.append((time_ns, ordinal))
            elif topic in tf_set:
                tf_raws[topic].append(raw)
            else:
                msg = bag.decode(topic, raw)
                scan.pose_stamps.append(stamp_ns(msg.header.stamp) * 1e-9)
                scan.pose_values.append(_pose_values(msg))
                scan.pose_frames.add(msg.header.frame_id.lstrip("/"))
                if hasattr(msg, "child_frame_id"):
                    scan.pose_child.add(msg.child_frame_id.lstrip("/"))
        for topic, raws in tf_raws.items():
            _add_tf(bag, scan, topic, raws)
        if not scan.image_stamps:
            raise DatasetError(f"image topic {choice.image} has no messages", bag.path)
        return scan

    def _setup_camera(self, bag: Bag, scan: _Scan) -> None:
        """Intrinsics from the camera_info (`bag_camera`); the depth must have the colour size."""
        choice = self.topics
        self.camera = bag_camera(bag, choice.image, choice.camera_info,
                                 bag.message(choice.image, *scan.image_refs[0]))
        size = (self.camera.intrinsics.width, self.camera.intrinsics.height)
        self.camera_origin = f"camera_info {choice.camera_info}"
        self.camera_distortion = self.camera.describe()
        if choice.depth is not None:
            depth = bag.decode(choice.depth, bag.message(choice.depth, *scan.depth_refs[0]))
            depth_size = (int(depth.width), int(depth.height))
            if depth_size != size:
                raise DatasetError(f"depth {choice.depth} is {depth_size[0]}x{depth_size[1]} but "
                                   f"{choice.image} is {size[0]}x{size[1]}: epg needs depth "
                                   "registered to the colour camera (e.g. aligned_depth_to_color), "
                                   "or pass --depth-topic none", bag.path)

    def _setup_frames(self, bag: Bag, scan: _Scan) -> None:
        choice = self.topics
        stamps = np.asarray(scan.image_stamps, dtype=np.int64)
        order = np.argsort(stamps, kind="stable")
        stamps = stamps[order]
        self._image_refs = [scan.image_refs[i] for i in order]
        frames = [scan.image_frames[i] for i in order]
        times = stamps.astype(np.float64) * 1e-9
        ids = [f"{choice.image}@{s // 1_000_000_000}.{s % 1_000_000_000:09d}" for s in stamps.tolist()]
        self._depth_refs: list[tuple[int, int] | None] = [None] * len(ids)
        depths: list[str | None] = [None] * len(ids)
        if choice.depth is not None:
            depths = self._match_depth(bag, scan, times, frames, ids)
        poses = np.full((len(ids), 4, 4), np.nan)
        tree = _tf_tree(scan)
        for frame in sorted(set(frames)):
            rows = np.flatnonzero(np.asarray(frames) == frame)
            T, ok, why = self._frame_poses(bag.path, tree, scan, frame, times[rows])
            poses[rows[ok]] = T[ok]
            for r, good, reason in zip(rows, ok, why):
                if not good:
                    self._skip(int(r), ids[r], reason)
        self._set_frames(ids, poses, ids, times, self.camera.intrinsics, depths=depths,
                         depth_scale=1.0, where=bag.path)
        if self.skipped:
            self.notes.append(f"{len(self.skipped)} of {len(ids)} frames have no pose at their "
                              f"stamp (first: {self.skipped[0].reason})")

    def _match_depth(self, bag: Bag, scan: _Scan, times: NDArray[np.float64], frames: list[str],
                     ids: list[str]) -> list[str | None]:
        choice = self.topics
        assert choice.depth is not None
        other = scan.depth_frames - set(frames)
        if other:
            raise DatasetError(f"depth {choice.depth} is in frame '{sorted(other)[0]}' but "
                               f"{choice.image} in '{frames[0]}': epg needs depth registered to the "
                               "colour camera (e.g. aligned_depth_to_color), or pass "
                               "--depth-topic none", bag.path)
        d_times = np.asarray(scan.depth_stamps, dtype=np.int64).astype(np.float64) * 1e-9
        d_order = np.argsort(d_times, kind="stable")
        match = d_order[nearest(d_times[d_order], times)]
        gap = np.abs(d_times[match] - times)
        tol = self.options.depth_tolerance_s
        close = gap <= tol
        if not close.any():
            raise DatasetError(f"depth without matching stamps: no {choice.depth} image within "
                               f"{tol * 1e3:g} ms of any {choice.image} frame (closest "
                               f"{gap.min() * 1e3:.1f} ms); pass --depth-tolerance S or "
                               "--depth-topic none", bag.path)
        depths: list[str | None] = [None] * len(ids)
        for i in np.flatnonzero(close):
            self._depth_refs[i] = scan.depth_refs[int(match[i])]
            depths[i] = f"{choice.depth}@{int(match[i])}"
        self.notes.append(f"depth matched for {int(close.sum())} of {len(ids)} frames within "
                          f"{tol * 1e3:g} ms (largest gap {gap[close].max() * 1e3:.1f} ms)")
        return depths

    def _frame_poses(self, path: Path, tree: TfTree, scan: _Scan, frame: str,
               times: NDArray[np.float64],
               ) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[str]]:
        """T_fixed_cam at `times` for images in `frame`, where they exist, and why not."""
        optical = frame.endswith("_optical_frame") or frame.endswith("_optical")
        if optical and self.options.camera_frame_is_body:
            raise DatasetError(f"image frame '{frame}' is an optical frame; "
                               "--camera-frame-is-body does not apply", path)
        if self.pose_topic is None:
            fixed = self._fixed_frame(tree, frame, path)
            T, ok, why = tree.lookup(fixed, frame, times)
            self.notes.append(f"poses from tf: {' -> '.join(reversed(tree.ancestors(frame)))}, "
                              f"in fixed frame '{fixed}'")
        else:
            T, ok, why = self._topic_poses(tree, scan, frame, times, path)
        if self.options.camera_frame_is_body:
            T = T @ OPTICAL_IN_BODY
            self.notes.append(f"image frame '{frame}' taken as a REP-103 body frame and rotated "
                              "to optical axes (--camera-frame-is-body)")
        elif not optical:
            self.notes.append(f"image frame '{frame}' is not an *_optical_frame: its axes are taken "
                              "as OpenCV's (x right, y down, z forward); if it is a body frame "
                              "(x forward, z up), pass --camera-frame-is-body")
        return T, ok, why

    def _fixed_frame(self, tree: TfTree, frame: str, path: Path) -> str:
        return fixed_frame_of(tree, frame, self.options.fixed_frame, path)

    def _topic_poses(self, tree: TfTree, scan: _Scan, frame: str, times: NDArray[np.float64],
                     path: Path) -> tuple[NDArray[np.float64], NDArray[np.bool_], list[str]]:
        """Poses from the pose topic, with the tf extrinsic from its frame to the image frame."""
        topic = self.pose_topic
        if not scan.pose_stamps:
            raise DatasetError(f"pose topic {topic} has no messages", path)
        if len(scan.pose_frames) > 1:
            raise DatasetError(f"pose topic {topic} changes frame ({', '.join(sorted(scan.pose_frames))})",
                               path)
        if len(scan.pose_child) > 1 and not self.options.pose_frame:
            raise DatasetError(f"pose topic {topic} changes child frame "
                               f"({', '.join(sorted(scan.pose_child))}); pass --pose-frame", path)
        world = next(iter(scan.pose_frames))
        body = self.options.pose_frame or (next(iter(scan.pose_child)) if scan.pose_child else frame)
        values = np.asarray(scan.pose_values, dtype=np.float64)
        samples = SampledPoses.from_samples(scan.pose_stamps, values[:, :3], values[:, 3:])
        T, ok = samples.at(times)
        why = ["" if good else f"no {topic} pose at {t:.3f} s (published {samples.span()})"
               for t, good in zip(times, ok)]
        chain = [world, body]
        if body != frame:
            T_ext, ok_ext, why_ext = tree.lookup(body, frame, times)
            T, ok = T @ T_ext, ok & ok_ext
            why = [a or b for a, b in zip(why, why_ext)]
            chain.append(frame)
        fixed = world
        if self.options.fixed_frame and self.options.fixed_frame.lstrip("/") != world:
            fixed = self.options.fixed_frame.lstrip("/")
            T_fw, ok_fw, why_fw = tree.lookup(fixed, world, times)
            T, ok = T_fw @ T, ok & ok_fw
            why = [a or b for a, b in zip(why, why_fw)]
            chain.insert(0, fixed)
        self.notes.append(f"poses from {topic}: {' -> '.join(chain)}, in fixed frame '{fixed}'")
        return T, ok, why

    # -- frames

    def _open_bag(self) -> Bag:
        if self._bag is None:
            self._bag = Bag(self.root)
        return self._bag

    def _fetch(self, topic: str, ref: tuple[int, int]) -> Any:
        with self._lock:
            bag = self._open_bag()
            raw = bag.message(topic, *ref)
            return bag.decode(topic, raw)

    def _load_colour(self, index: int) -> NDArray[np.uint8]:
        topic = self.topics.image
        msg = self._fetch(topic, self._image_refs[index])
        with reading(self.root, f"cannot decode {self._images[index]}"):
            intr = self.camera.intrinsics
            image = decode_colour(self.topics.image_type, msg, (intr.width, intr.height))
        return self.camera.rectify(image)

    def _load_depth(self, index: int) -> NDArray[np.float32]:
        topic = self.topics.depth
        ref = self._depth_refs[index]
        assert topic is not None and ref is not None
        msg = self._fetch(topic, ref)
        with reading(self.root, f"cannot decode the depth of {self._images[index]}"):
            depth = decode_depth(msg)
        return self.camera.rectify(depth, nearest_pixel=True)

    def frame(self, index: int) -> Frame:
        base = super().frame(index)
        has_depth = self._depth_refs[index] is not None
        return replace(base, image_path=self.root, depth_path=None,
                       image_loader=partial(self._load_colour, index),
                       depth_loader=partial(self._load_depth, index) if has_depth else None)

    @property
    def up(self) -> NDArray[np.float64]:
        """REP-103: +z of the fixed frame."""
        return np.array([0.0, 0.0, 1.0])

    def close(self) -> None:
        """Close the bag opened to decode frames (reopened when another frame is asked for)."""
        with self._lock:
            if self._bag is not None:
                self._bag.close()
                self._bag = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_bag"], state["_lock"] = None, None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "storage": self.storage, "image_topic": self.topics.image,
                "depth_topic": self.topics.depth, "camera_info_topic": self.topics.camera_info,
                "pose_topic": self.pose_topic,
                "depth_tolerance_s": self.options.depth_tolerance_s, "notes": list(self.notes)}


# ---- what a bag holds -----------------------------------------------------------------------

def tf_tree_lines(tree: TfTree) -> list[str]:
    """The tf tree as indented text, one frame a line, with how each link is published."""
    kids = tree.children()
    lines: list[str] = []

    def how(frame: str) -> str:
        if frame in tree.static:
            return "  (static)"
        if frame in tree.dynamic:
            link = tree.dynamic[frame]
            span = link.times[-1] - link.times[0] if len(link) > 1 else 0.0
            rate = f", {(len(link) - 1) / span:.1f} Hz" if span > 0 else ""
            return f"  ({len(link)} samples{rate})"
        return ""

    # an explicit stack, not recursion: a chain of thousands of frames is a valid tree
    stack: list[tuple[str, str, bool, bool]] = [(root, "", True, True) for root in reversed(tree.roots())]
    while stack:
        frame, prefix, last, top = stack.pop()
        lines.append(frame + how(frame) if top else f"{prefix}{'└─ ' if last else '├─ '}{frame}{how(frame)}")
        below = prefix if top else prefix + ("   " if last else "│  ")
        children = kids.get(frame, [])
        stack += [(child, below, k == len(children) - 1, False) for k, child in enumerate(children)][::-1]
    return lines


def bag_summary(path: str | Path, options: ReaderOptions | None = None) -> dict[str, Any]:
    """What `epg bag info` prints: topics (type, count, rate), the tf tree, the time span and
    what `epg build` would use (or why it cannot decide: `build_error`)."""
    path = Path(path)
    with Bag(path) as bag:
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        counts: dict[str, int] = defaultdict(int)
        scan = _Scan()
        tf_topics = set(bag.topics_of(TF))
        tf_raws: dict[str, list[bytes]] = defaultdict(list)
        for topic, time_ns, raw in bag.messages(sorted(bag.types)):
            first.setdefault(topic, time_ns)
            last[topic] = time_ns
            counts[topic] += 1
            if topic in tf_topics:
                tf_raws[topic].append(raw)
        for topic, raws in tf_raws.items():
            _add_tf(bag, scan, topic, raws)
        tree = _tf_tree(scan)
        topics = []
        for topic in sorted(bag.types):
            span = (last.get(topic, 0) - first.get(topic, 0)) * 1e-9
            n = counts.get(topic, 0)
            topics.append({"topic": topic, "type": bag.types[topic], "count": n,
                           "rate_hz": round((n - 1) / span, 3) if n > 1 and span > 0 else None})
        summary: dict[str, Any] = {
            "path": str(path), "storage": bag.storage,
            "start_s": bag.start_ns * 1e-9, "end_s": bag.end_ns * 1e-9,
            "duration_s": (bag.end_ns - bag.start_ns) * 1e-9, "topics": topics,
            "tf": {"frames": [{"frame": child, "parent": parent,
                               "static": child in tree.static, "messages": tree.counts.get(child, 0)}
                              for child, parent in sorted(tree.parent.items())],
                   "roots": tree.roots(), "tree": tf_tree_lines(tree)}}
    try:
        sequence = RosbagSequence(path, options)
    except DatasetError as exc:
        summary["build_error"] = str(exc)
        return summary
    table = sequence.pose_table()
    summary["build"] = {
        "image_topic": sequence.topics.image, "depth_topic": sequence.topics.depth,
        "camera_info_topic": sequence.topics.camera_info, "pose_topic": sequence.pose_topic,
        "frames": sequence.num_frames, "frames_with_pose": len(table),
        "skipped_poses": len(sequence.skipped), "intrinsics": sequence.intrinsics.to_dict(),
        "camera": f"{sequence.camera_origin}: {sequence.camera_distortion}", "notes": sequence.notes}
    return summary
