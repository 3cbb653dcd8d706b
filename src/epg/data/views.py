"""A frame's pixels from wherever its sequence lives, by the frame id a map stores.

A map keeps, per node, its sequence's description (`PosedSequence.describe()`: format, root,
bag topics) and the frame id. `FrameViews` turns the two back into pixels: a file reader's
frame id is a path below the root; a bag's is `TOPIC@SEC.NANOSEC`, found through the bag's
index (messages of that topic near that bag time, matched by header stamp, never a scan of
the whole bag unless the recorder's clock is far off); depth comes from the reader (or the
bag's depth topic, nearest stamp within the build's tolerance). Open sources and decoded
frames are kept in small LRU caches; `close()` (or `with`) releases the bags.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.common import ListedSequence
from epg.data.detect import open_sequence
from epg.data.frame import Frame, PosedSequence, read_rgb
from epg.data.options import DEFAULT_DEPTH_TOLERANCE_S, ReaderOptions
from epg.data.rosbag import (
    Bag,
    CameraModel,
    bag_camera,
    decode_colour,
    decode_depth,
    header_stamp,
    is_bag,
    reading,
)
from epg.errors import DatasetError

SOURCE_CACHE = 4
"""Sources kept open (a bag holds its file; a reader its parsed text files)."""
FRAME_CACHE = 32
"""Decoded colour frames kept (a thumbnail grid asks for the same nodes again)."""
BAG_WINDOW_NS = (2_000_000_000, 5_000_000_000)
"""Bag time searched before / after a header stamp: recorders write a message shortly after
its stamp; outside this window the topic's stamps are read once into a table."""


def frame_stamp(frame_id: str) -> tuple[str, int]:
    """(topic, header stamp ns) of a bag frame id `TOPIC@SEC.NANOSEC`."""
    topic, _, stamp = frame_id.rpartition("@")
    sec, _, nsec = stamp.partition(".")
    if not topic or not sec.isdigit() or not nsec.isdigit():
        raise DatasetError(f"'{frame_id}' is not a bag frame id (TOPIC@SEC.NANOSEC)")
    return topic, int(sec) * 1_000_000_000 + int(nsec.ljust(9, "0")[:9])


def source_root(description: dict[str, Any], data_root: str | Path | None = None) -> Path:
    """Where a sequence lies: its recorded root, or `data_root` when the data moved (a bag
    file given as `data_root` is that bag; a folder holds the bag under its name)."""
    root = Path(str(description.get("root", "")))
    if data_root is None:
        return root
    moved = Path(data_root)
    if description.get("format") == "rosbag" and not is_bag(moved):
        return moved / root.name
    return moved


class FrameSource(ABC):
    """The frames of one sequence, by frame id."""

    def __init__(self, root: Path) -> None:
        self.root = root

    @abstractmethod
    def image(self, frame_id: str) -> NDArray[np.uint8]:
        """RGB uint8 [H, W, 3]; DatasetError naming the source when it cannot be read."""

    @abstractmethod
    def depth(self, frame_id: str) -> NDArray[np.float32] | None:
        """Depth in metres [H, W], NaN where invalid; None when the source has none."""

    def close(self) -> None:
        """Release open files."""


class FileSource(FrameSource):
    """A file reader's frames: the colour image is `root / frame_id`, unless the reader
    undistorts its frames (`undistorted` in the description: a TUM camera); depth, and those
    images, go through the reader (opened once, with the options the build used), which knows
    its layout's depth files."""

    def __init__(self, root: Path, description: dict[str, Any]) -> None:
        super().__init__(root)
        self.format = str(description.get("format", "folder"))
        self.options = ReaderOptions.from_dict(description.get("reader_options"), str(root))
        self.through_reader = bool(description.get("undistorted"))
        self._sequence: PosedSequence | None = None

    def _frame(self, frame_id: str) -> Frame:
        if self._sequence is None:
            self._sequence = open_sequence(self.root, self.format, self.options)
        sequence = self._sequence
        index = sequence.index_of(frame_id) if isinstance(sequence, ListedSequence) else None
        if index is None:
            raise DatasetError(f"frame {frame_id} is not in the dataset", self.root)
        return sequence.frame(index)

    def image(self, frame_id: str) -> NDArray[np.uint8]:
        if self.through_reader:
            return self._frame(frame_id).image()
        return read_rgb(self.root / frame_id)

    def depth(self, frame_id: str) -> NDArray[np.float32] | None:
        return self._frame(frame_id).depth()

    def close(self) -> None:
        if self._sequence is not None:
            self._sequence.close()
            self._sequence = None


class BagSource(FrameSource):
    """A bag's frames: the message of the frame's topic whose header stamp is the frame's,
    decoded and undistorted with the bag's camera_info (as the build saw it)."""

    def __init__(self, root: Path, description: dict[str, Any]) -> None:
        super().__init__(root)
        self.image_topic = str(description.get("image_topic") or "")
        self.depth_topic = description.get("depth_topic")
        self.info_topic = str(description.get("camera_info_topic") or "")
        self.tolerance_ns = int(float(description.get("depth_tolerance_s",
                                                      DEFAULT_DEPTH_TOLERANCE_S)) * 1e9)
        self.bag = Bag(root)
        self._camera: CameraModel | None = None
        self._tables: dict[str, dict[int, tuple[int, int]]] = {}

    def _near(self, topic: str, stamp: int, before: int, after: int,
              ) -> list[tuple[int, bytes]]:
        """(header stamp, raw message) of `topic`'s messages in bag time [stamp - before,
        stamp + after], through the bag's index."""
        ros2 = not self.bag.ros1
        out = []
        for _, _, raw in self.bag.messages([topic], max(stamp - before, 0), stamp + after):
            with reading(self.root, f"cannot read the header of a {topic} message"):
                out.append((header_stamp(raw, ros2)[0], raw))
        return out

    def _message(self, topic: str, stamp: int) -> bytes:
        for found, raw in self._near(topic, stamp, *BAG_WINDOW_NS):
            if found == stamp:
                return raw
        table = self._tables.get(topic)
        if table is None:
            table = self._tables[topic] = self._stamp_table(topic)
        ref = table.get(stamp)
        if ref is None:
            raise DatasetError(f"no {topic} message with header stamp {stamp * 1e-9:.9f} s", self.root)
        return self.bag.message(topic, *ref)

    def _stamp_table(self, topic: str) -> dict[int, tuple[int, int]]:
        """Header stamp -> (bag time, ordinal) of every message of `topic` (one pass)."""
        table: dict[int, tuple[int, int]] = {}
        seen: dict[int, int] = {}
        for _, time_ns, raw in self.bag.messages([topic]):
            ordinal = seen.get(time_ns, 0)
            seen[time_ns] = ordinal + 1
            with reading(self.root, f"cannot read the header of a {topic} message"):
                table.setdefault(header_stamp(raw, not self.bag.ros1)[0], (time_ns, ordinal))
        return table

    def camera(self, first_image: bytes) -> CameraModel:
        if self._camera is None:
            self._camera = bag_camera(self.bag, self.image_topic, self.info_topic, first_image)
        return self._camera

    def image(self, frame_id: str) -> NDArray[np.uint8]:
        topic, stamp = frame_stamp(frame_id)
        if topic not in self.bag.types:
            raise DatasetError(f"the bag has no topic {topic}", self.root)
        raw = self._message(topic, stamp)
        camera = self.camera(raw)
        with reading(self.root, f"cannot decode {frame_id}"):
            size = (camera.intrinsics.width, camera.intrinsics.height)
            image = decode_colour(self.bag.types[topic], self.bag.decode(topic, raw), size)
        return camera.rectify(image)

    def depth(self, frame_id: str) -> NDArray[np.float32] | None:
        if not self.depth_topic:
            return None
        topic, stamp = frame_stamp(frame_id)
        near = self._near(str(self.depth_topic), stamp, *BAG_WINDOW_NS)
        if not near:
            return None
        gap, raw = min(((abs(found - stamp), raw) for found, raw in near), key=lambda g: g[0])
        if gap > self.tolerance_ns:
            return None
        camera = self.camera(self._message(topic, stamp))
        with reading(self.root, f"cannot decode the depth of {frame_id}"):
            depth = decode_depth(self.bag.decode(str(self.depth_topic), raw))
        return camera.rectify(depth, nearest_pixel=True)

    def close(self) -> None:
        self.bag.close()


def open_source(description: dict[str, Any], data_root: str | Path | None = None) -> FrameSource:
    """The frames of the sequence a map describes; DatasetError naming the source when it is
    not on this machine."""
    root = source_root(description, data_root)
    fmt = str(description.get("format", "folder"))
    if not root.exists():
        raise DatasetError(f"the {fmt} source of the map's frames is not on this machine", root)
    if fmt == "rosbag":
        return BagSource(root, description)
    return FileSource(root, description)


class FrameViews:
    """Pixels of frames by (sequence description, frame id), sources opened lazily and kept in
    an LRU of SOURCE_CACHE, decoded frames in one of FRAME_CACHE; thread-safe; `close()` or
    `with` releases every open bag."""

    def __init__(self, data_root: str | Path | None = None, sources: int = SOURCE_CACHE,
                 frames: int = FRAME_CACHE) -> None:
        self.data_root = data_root
        self._max_sources, self._max_frames = sources, frames
        self._sources: OrderedDict[tuple[str, str], FrameSource] = OrderedDict()
        self._frames: OrderedDict[tuple[str, str], NDArray[np.uint8]] = OrderedDict()
        self._lock = threading.RLock()

    def source(self, description: dict[str, Any]) -> FrameSource:
        key = (str(description.get("format")), str(source_root(description, self.data_root)))
        with self._lock:
            if key in self._sources:
                self._sources.move_to_end(key)
                return self._sources[key]
            source = self._sources[key] = open_source(description, self.data_root)
            while len(self._sources) > self._max_sources:
                self._sources.popitem(last=False)[1].close()
            return source

    def image(self, description: dict[str, Any], frame_id: str) -> NDArray[np.uint8]:
        key = (str(source_root(description, self.data_root)), frame_id)
        with self._lock:
            if key in self._frames:
                self._frames.move_to_end(key)
                return self._frames[key]
            image = self.source(description).image(frame_id)
            self._frames[key] = image
            while len(self._frames) > self._max_frames:
                self._frames.popitem(last=False)
            return image

    def depth(self, description: dict[str, Any], frame_id: str) -> NDArray[np.float32] | None:
        with self._lock:
            return self.source(description).depth(frame_id)

    def locator(self, description: dict[str, Any], frame_id: str) -> str:
        """Where a frame is, for a person or a script: a file path, or `BAG#TOPIC@STAMP`."""
        root = source_root(description, self.data_root)
        if description.get("format") == "rosbag":
            return f"{root}#{frame_id}"
        return str(root / frame_id)

    def close(self) -> None:
        with self._lock:
            while self._sources:
                self._sources.popitem()[1].close()
            self._frames.clear()

    def __enter__(self) -> FrameViews:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
