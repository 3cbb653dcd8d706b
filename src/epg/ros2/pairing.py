"""Messages off the bus made into posed frames: a rolling tf buffer, colour/depth pairing by
stamp (message_filters' ApproximateTime with a tolerance), and the counts of what was dropped.

Nothing here decodes pixels: a pair is (colour message, depth message or None, camera pose),
decoded later by the feeder. Every rejection is a `Drops` entry (a kind and a one-line
reason), never an exception out of the bus loop.
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.rosbag import OPTICAL_IN_BODY, fixed_frame_of, transform_values
from epg.data.tftree import TfError, TfTree
from epg.errors import DatasetError
from epg.ros2.settings import DEFAULT_SLOP_S, DEFAULT_WAIT_S

TF_HORIZON_S = 30.0
"""Seconds of /tf samples kept per link (tf2's default cache is 10 s)."""
TF_SAMPLES = 4096
LOG_EVERY_S = 5.0
SIZE, ENCODING, TRANSFORM, STAMP = "size", "encoding", "transform", "stamp"
UNPAIRED, BACKLOG, UNDECODABLE, REFUSED, CAMERA, ANSWER, FAILED = (
    "unpaired",
    "backlog",
    "undecodable",
    "refused",
    "camera_info",
    "answer",
    "failed",
)
"""The kinds of drop: a message's size or step is wrong, its encoding unknown, its transform NaN/inf,
its stamp goes backwards; a colour frame found no depth or tf, the backlog was full, a sample did not
deserialize or decode, the map refused a frame, a CameraInfo was unusable, an answer failed,
feeding failed unexpectedly (a bug: counted with its exception, the feeding goes on)."""
BUS = "the ROS 2 bus"
"""Where a bus error happened (in place of a bag's path)."""


@dataclass
class Drops:
    """Dropped messages and frames by kind; one log line per kind per `every_s`."""

    log: Callable[[str], None] = lambda _m: None
    every_s: float = LOG_EVERY_S
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    _pending: dict[str, tuple[int, str]] = field(default_factory=dict)
    _last_log: dict[str, float] = field(default_factory=dict)

    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, kind: str, reason: str, count: int = 1) -> None:
        """Count `count` drops of `kind` (the bus, feeding and answering threads all do)."""
        with self._lock:
            self.counts[kind] += count
            n, first = self._pending.get(kind, (0, reason))
            self._pending[kind] = (n + count, first)
        self.flush(kind)

    def flush(self, kind: str | None = None, force: bool = False) -> None:
        now = time.monotonic()
        for k in [kind] if kind is not None else list(self._pending):
            with self._lock:
                due = k in self._pending and (force or now - self._last_log.get(k, -math.inf) >= self.every_s)
                if not due:
                    continue
                n, first = self._pending.pop(k)
                self._last_log[k] = now
                self.log(f"dropped {n} ({k}) in {self.every_s:g} s, e.g. {first}; {self.counts[k]} in all")

    def to_json(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self.counts.items()))


def finite_transform(values: list[float]) -> str | None:
    """Why a transform [tx ty tz qx qy qz qw] is unusable (NaN/inf, zero quaternion), or None."""
    v = np.asarray(values, np.float64)
    if not np.isfinite(v).all():
        return "transform holds NaN or inf"
    if np.linalg.norm(v[3:]) < 1e-9:
        return "transform has a zero quaternion"
    return None


class TfBuffer:
    """Static links and the last TF_HORIZON_S of dynamic samples, as a `TfTree` on demand."""

    def __init__(self) -> None:
        self.static: dict[str, tuple[str, list[float]]] = {}
        self.samples: dict[str, tuple[str, deque[tuple[float, list[float]]]]] = {}
        self._tree: TfTree | None = None

    def add(self, msg: Any, static: bool, drops: Drops) -> None:
        """The transforms of a TFMessage; a bad one (NaN/inf, stamp backwards) is dropped."""
        for t in msg.transforms:
            parent, child = str(t.header.frame_id).lstrip("/"), str(t.child_frame_id).lstrip("/")
            values = transform_values(t.transform)
            problem = finite_transform(values)
            if problem is not None:
                drops.add(TRANSFORM, f"{parent} -> {child}: {problem}")
                continue
            if static:
                self.static[child] = (parent, values)
            else:
                stamp = int(t.header.stamp.sec) + int(t.header.stamp.nanosec) * 1e-9
                link = self.samples.setdefault(child, (parent, deque(maxlen=TF_SAMPLES)))[1]
                if link and stamp < link[-1][0]:
                    drops.add(
                        STAMP,
                        f"{parent} -> {child}: stamp {stamp:.3f} s goes backwards (last {link[-1][0]:.3f} s)",
                    )
                    continue
                link.append((stamp, values))
                while link and link[0][0] < stamp - TF_HORIZON_S:
                    link.popleft()
            self._tree = None

    def tree(self) -> TfTree:
        """The tree of what is buffered (TfError when links conflict: two parents, a cycle)."""
        if self._tree is None:
            blocks = [
                (parent, child, np.asarray([s for s, _ in rows]), np.asarray([v for _, v in rows]))
                for child, (parent, rows) in self.samples.items()
                if rows
            ]
            static = [
                (parent, child, values)
                for child, (parent, values) in self.static.items()
                if child not in self.samples
            ]
            self._tree = TfTree.from_transforms(static, [], blocks)
        return self._tree


@dataclass
class Pending:
    """A colour message waiting for its depth and its pose."""

    stamp_ns: int
    msg: Any
    frame: str
    since: float


@dataclass
class Paired:
    """A colour message, its depth message (or None) and T_fixed_cam (OpenCV camera axes)."""

    stamp_ns: int
    colour: Any
    depth: Any | None
    pose: NDArray[np.float64]
    frame: str
    taken: float = 0.0
    """When the colour message was taken off the bus (time.monotonic)."""


class Pairer:
    """Colour frames matched to the nearest depth within `slop_s` and posed from tf at their
    stamp. A frame is released once a depth at or after its stamp arrived (no closer one can
    come) or `wait_s` passed, and once tf covers its stamp; else it is dropped with why."""

    def __init__(
        self,
        fixed_frame: str | None = None,
        camera_frame: str | None = None,
        camera_frame_is_body: bool = False,
        with_depth: bool = True,
        slop_s: float = DEFAULT_SLOP_S,
        wait_s: float = DEFAULT_WAIT_S,
    ) -> None:
        self.fixed_frame, self.camera_frame = fixed_frame, camera_frame
        self.camera_frame_is_body, self.with_depth = camera_frame_is_body, with_depth
        self.slop_ns, self.wait_s = int(slop_s * 1e9), wait_s
        self.tf = TfBuffer()
        self.colour: deque[Pending] = deque()
        self.depth: deque[tuple[int, Any]] = deque(maxlen=64)
        self.fixed: str | None = None
        """The fixed frame in use (the flag, else map / odom / the tf root), once known."""
        self._last: dict[str, int] = {}

    def _forward(self, kind: str, stamp_ns: int, drops: Drops) -> bool:
        last = self._last.get(kind)
        if last is not None and stamp_ns < last:
            drops.add(
                STAMP, f"{kind}: stamp {stamp_ns * 1e-9:.3f} s goes backwards (last {last * 1e-9:.3f} s)"
            )
            return False
        self._last[kind] = stamp_ns
        return True

    def add_colour(self, stamp_ns: int, msg: Any, drops: Drops) -> None:
        if self._forward("colour", stamp_ns, drops):
            frame = self.camera_frame or str(msg.header.frame_id).lstrip("/")
            self.colour.append(Pending(stamp_ns, msg, frame, time.monotonic()))

    def add_depth(self, stamp_ns: int, msg: Any, drops: Drops) -> None:
        if self._forward("depth", stamp_ns, drops):
            self.depth.append((stamp_ns, msg))

    def _depth_for(self, stamp_ns: int) -> tuple[Any | None, bool]:
        """(nearest depth within the slop or None, whether a later one may still come)."""
        best, gap = None, self.slop_ns + 1
        for d_stamp, msg in self.depth:
            if abs(d_stamp - stamp_ns) < gap:
                best, gap = msg, abs(d_stamp - stamp_ns)
        newest = self.depth[-1][0] if self.depth else -1
        return best, newest < stamp_ns

    def release(self, drops: Drops) -> list[Paired]:
        """The frames ready now, oldest first."""
        out: list[Paired] = []
        now = time.monotonic()
        while self.colour:
            item = self.colour[0]
            late = now - item.since > self.wait_s
            depth, more = self._depth_for(item.stamp_ns) if self.with_depth else (None, False)
            if self.with_depth and more and not late:
                break
            pose, why = self._pose(item)
            if pose is None and not late and why == "":
                break
            self.colour.popleft()
            if pose is None:
                drops.add(UNPAIRED, why or "no tf at its stamp")
            elif self.with_depth and depth is None:
                drops.add(UNPAIRED, f"no depth within {self.slop_ns * 1e-6:g} ms of its stamp")
            else:
                out.append(Paired(item.stamp_ns, item.msg, depth, pose, item.frame, item.since))
        return out

    def _pose(self, item: Pending) -> tuple[NDArray[np.float64] | None, str]:
        """T_fixed_cam at the frame's stamp; (None, '') while tf may still cover it, (None,
        why) when it never will (frames that never connect, bad links)."""
        try:
            tree = self.tf.tree()
            if item.frame not in tree.frames:
                return None, ""
            fixed = fixed_frame_of(tree, item.frame, self.fixed_frame, BUS)
            T, ok, why = tree.lookup(fixed, item.frame, np.asarray([item.stamp_ns * 1e-9]))
        except (TfError, DatasetError) as exc:
            return None, str(exc)
        if not ok[0]:
            newest = self._newest_tf()
            return None, "" if newest is None or newest < item.stamp_ns * 1e-9 else why[0]
        self.fixed = fixed
        pose = T[0] @ OPTICAL_IN_BODY if self.camera_frame_is_body else T[0]
        return pose, ""

    def _newest_tf(self) -> float | None:
        stamps = [rows[-1][0] for _, rows in self.tf.samples.values() if rows]
        return min(stamps) if stamps else None
