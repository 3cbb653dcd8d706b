"""Live maps: one object a robot's process (or `epg serve`) feeds frames while it drives.

`LiveMap` wraps `epg.mapping.online.OnlineBuilder` (final embeddings, background encoding):

- `add(...)` / `add_many([...])` take frames (colour JPEG/PNG bytes or RGB array, optional
  depth, pose 4x4 or `pose_from_position_quaternion`, stamp, optional intrinsics and frame id)
  and answer at once what the cell sampler did (`FrameAck`: new cell, visit extended, revisit,
  revisit ignored) with a sequence number;
- frames that become nodes (a visit's best-centred frame when the visit ends) are encoded on a
  background thread in batches; each batch publishes a new `MapSearch` snapshot, so a query
  sees the map as of one moment and never a node without its embedding (`search()`);
- the queue of nodes waiting for their encoders is bounded: when it holds `queue_limit`,
  `add_many` raises `LiveBusyError` (retry after `retry_after_s`), never grows memory;
- every frame is journalled (`epg.io.journal`, beside the map as NAME.journal, the pixels only
  of frames the sampler keeps) before it is acknowledged; `open` replays the journal and
  `compact()` / `close()` fold it into the map file atomically (node images go to
  NAME.frames/), so a compacted live map is a normal map: the offline build of its frames,
  with the re-localization profile and verdict `epg build` stores.

The encoders must be fitted before the first frame (docs/design.md section 25): a VLAD
encoder needs its vocabulary and PCA from `epg fit-vocab` (`vocab=`); without one creating the
map fails with an EncoderError that says so, because a live map cannot fit on frames it has
not seen, and a PCA refitted as nodes arrive would change every embedding already served.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import math
import re
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg import checks
from epg.data.frame import Frame, read_depth, read_rgb
from epg.data.fusion import fuse_depth_frames
from epg.data.trajectory import Trajectory
from epg.encoders.base import Encoder, encoder_from_saved
from epg.errors import EpgError
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import GridConfig
from epg.geometry.points import VOXEL_RANGE
from epg.geometry.poses import pose_problems, tum_to_matrix
from epg.graph.epg import (
    HELD_OUT_BUNDLE,
    HELD_OUT_EMBEDDING,
    HELD_OUT_POSE,
    HELD_OUT_PREFIX,
    EmbeddingPoseGraph,
)
from epg.graph.scene import attach_scene_cloud
from epg.graph.storage import load_map, save_map
from epg.io.atomic import write_bytes_atomic
from epg.io.images import decode_image_bytes, encode_image
from epg.io.journal import FsyncPolicy, Journal, Record, remove_journal, scan
from epg.mapping.build import create_map_encoders
from epg.mapping.builder import BuildConfig
from epg.mapping.correct import CORRECTED_KEY, CorrectionReport, correct_map
from epg.mapping.heldout import HELD_OUT_BUNDLES, HELD_OUT_WIDTH, OnlineHeldOut, spread_runs
from epg.mapping.online import OnlineBuilder
from epg.mapping.sampler import Key
from epg.presets import resolve_environment
from epg.tasks.query import MapSearch
from epg.tasks.schema import FrameAckAnswer, LiveStatus
from epg.tasks.verdict import calibrate_and_store

SESSION, FRAME, PIXELS, HELD_OUT = 1, 2, 3, 4
"""Journal record kinds."""
DEFER_S = 1.0
"""A kept frame's pixels wait this long for a better frame of the same visit to supersede
them before they are journalled anyway: the window a crash may lose (docs/design.md section 25)."""
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
DEFAULT_QUEUE_LIMIT = 64
"""Nodes waiting for their encoders before `add_many` says busy (a few seconds of encoding)."""
DEFAULT_BATCH = 8
MAX_BATCH_FRAMES = 256
"""Frames one `add_many` call (one HTTP request) may carry."""
ACTIONS = ("new_cell", "visit_extended", "revisit", "revisit_ignored")
LATENCY_WINDOW = 2000
WARM_FRAME_SHAPE = (480, 640, 3)
"""The blank frame the encoders are warmed on when the map has no camera yet (VGA)."""


class LiveBusyError(EpgError):
    """The encoding queue is full: retry after `retry_after_s` (HTTP 429)."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


@dataclass
class LiveFrame:
    """One frame as a robot sends it."""

    colour: bytes | NDArray[np.uint8]
    """JPEG/PNG bytes, or RGB uint8 [H, W, 3]."""
    pose: ArrayLike
    """T_world_cam 4x4 in the map's world (OpenCV camera axes, metres)."""
    stamp: float
    """Seconds, non-decreasing."""
    depth: bytes | NDArray[Any] | None = None
    """16-bit PNG bytes (value x depth_scale = metres) or float32 metres [H, W]."""
    depth_scale: float = 0.001
    intrinsics: Intrinsics | None = None
    """Needed on a session's first frame; later frames keep the session's camera."""
    frame_id: str | None = None


def pose_from_position_quaternion(position: ArrayLike, quaternion_xyzw: ArrayLike) -> NDArray[np.float64]:
    """T_world_cam from a position and a unit quaternion (x, y, z, w: ROS order)."""
    values = np.concatenate([np.asarray(position, np.float64).reshape(3),
                             np.asarray(quaternion_xyzw, np.float64).reshape(4)])
    return np.asarray(tum_to_matrix(values), np.float64)


@dataclass
class _Held:
    """The pixels of the open visit's best frame, not yet journalled."""

    seq: int
    image: bytes
    ext: str
    depth: bytes
    since: float
    """When the first unjournalled candidate of this visit was kept..."""
    first: int
    """... and its seq: a crash now loses the frames from it on."""


@dataclass(frozen=True)
class FrameAck:
    """What the sampler did with one frame."""

    seq: int
    """The frame's number in this session of the map (the map's frame index)."""
    action: str
    """new_cell | visit_extended | revisit (may replace the cell's node) | revisit_ignored
    (the cell was written less than min_revisit_s ago)."""
    visit_ended: bool
    """The frame ended a visit whose best frame is now queued to become a node."""
    kept: bool
    """The frame is the best of its visit so far: its pixels are journalled."""

    def to_json(self) -> FrameAckAnswer:
        return {"seq": self.seq, "action": self.action, "visit_ended": self.visit_ended, "kept": self.kept}


def live_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """The map file, its journal and its node-image folder."""
    path = Path(path)
    stem = path.with_suffix("")
    return path, stem.with_name(stem.name + ".journal"), stem.with_name(stem.name + ".frames")


def check_name(name: str) -> str:
    if not NAME_PATTERN.match(name or ""):
        raise EpgError(f"'{name}' is not a map name (letters, digits, '_', '-', '.'; at most 64)")
    return name


def create_live_map(folder: str | Path, name: str, semantic: str | None = None,
                    localization: str | None = None, environment: str | None = None,
                    vocab: str | Path | None = None, up: ArrayLike | None = None,
                    device: str | None = None, scene_cloud: float | None = None, close_loops: bool = False,
                    **options: Any) -> LiveMap:
    """A new empty live map FOLDER/NAME.epg with these encoders (None: the defaults of
    `epg build`; a VLAD encoder needs `vocab`), open for frames (`options`: LiveMap's).
    `scene_cloud`: a voxel (metres): every compaction fuses the nodes' depth images into the
    map's scene cloud (ICP re-localization, cloud-verified alignment), as `epg build
    --scene-cloud` fuses a dataset's. `close_loops`: every compaction closes the loops the new
    nodes make (`epg.tasks.loops.LiveLoops`, iSAM2) and re-poses the map as `correct` does."""
    if scene_cloud is not None:
        checks.in_range("scene_cloud", scene_cloud, *VOXEL_RANGE)
    path = Path(folder) / f"{check_name(name)}.epg"
    if not Path(folder).is_dir():
        raise EpgError("the live maps folder does not exist", folder)
    if path.exists() or live_paths(path)[1].exists():
        raise EpgError(f"a map named '{name}' already exists", path)
    encoders, _ = create_map_encoders(semantic, localization, vocab, device)
    env = resolve_environment([], environment)[0]
    x, y, z = (float(v) for v in np.asarray(up if up is not None else (0, 0, 1), np.float64).reshape(3))
    grid = GridConfig(dl=env.dl, up=(x, y, z))
    config = BuildConfig(grid=grid, environment=env.name)
    builder = OnlineBuilder(encoders, config, final=True, encode_inline=False,
                            sequence=_sequence_entry(path, 0))
    graph = builder.snapshot()
    graph.build["live"] = {"folded": None} | ({"scene_cloud": float(scene_cloud)} if scene_cloud else {}) | (
        {"close_loops": True} if close_loops else {})
    save_map(graph, path)
    return LiveMap(path, device=device, **options)


def _sequence_entry(path: Path, session: int) -> dict[str, Any]:
    return {"name": f"{path.stem}-live-{session}", "format": "live",
            "root": str(live_paths(path)[2].resolve()), "offset": [0, 0, 0]}


def _build_config(graph: EmbeddingPoseGraph) -> BuildConfig:
    c = graph.build.get("config", {})
    return BuildConfig(grid=graph.grid, min_revisit_s=float(c.get("min_revisit_s", 10.0)),
                       policy=c.get("policy", "latest"), edge_max_angle_deg=c.get("edge_max_angle_deg"),
                       environment=c.get("environment", "indoor"))


class LiveMap:
    """A live map at `path` (made by `create_live_map`), its journal replayed, open for frames.

    `fsync`: `batch` (default: every `add_many` is on disk before it returns) or `interval`
    (`fsync_interval_s`; a crash loses at most that window). `queue_limit` nodes may wait for
    the encoders; `batch_size` are encoded at a time. One process opens a map at a time (a
    lock file, NAME.lock)."""

    def __init__(self, path: str | Path, fsync: FsyncPolicy = "batch", fsync_interval_s: float = 0.2,
                 queue_limit: int = DEFAULT_QUEUE_LIMIT, batch_size: int = DEFAULT_BATCH,
                 device: str | None = None, log: Callable[[str], None] | None = None) -> None:
        self.path, self.journal_path, self.frames_dir = live_paths(path)
        self.name = self.path.stem
        self.fsync, self.fsync_interval_s = fsync, fsync_interval_s
        self.queue_limit, self.batch_size = queue_limit, batch_size
        self.device = device
        self.log = log or (lambda _m: None)
        self._lock_file = self._take_lock()
        self._cond = threading.Condition()
        self._stop = False
        self._closed = False
        self._compacting = False
        self._in_flight = 0
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._ended_at: dict[int, float] = {}
        self.encoded = 0
        self.encode_seconds = 0.0
        self.version = 0
        self.error: str | None = None
        try:
            self._open_session()
        except BaseException:
            self._release_lock()
            raise
        self._worker = threading.Thread(target=self._work, name=f"epg-live-{self.name}", daemon=True)
        self._worker.start()

    # --- opening -------------------------------------------------------------------------------
    def _take_lock(self) -> Any:
        if not self.path.is_file():
            raise EpgError("no such live map", self.path)
        handle = open(self.path.with_suffix(".lock"), "a+")  # noqa: SIM115 (held until close)
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            raise EpgError("the live map is open in another process (a running 'epg serve --live-dir' "
                           "compacts it when it stops)", self.path) from None
        return handle

    def _release_lock(self) -> None:
        with contextlib.suppress(OSError):
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()

    def _open_session(self) -> None:
        """Load the map, start the builder on it and replay (or start) the journal."""
        graph = load_map(self.path, mmap=False, verify=True)
        runtime = {"device": self.device} if self.device else {}

        def saved() -> dict[str, Encoder]:
            return {m: encoder_from_saved(d, graph.encoder_state.get(m, {}), **runtime)
                    for m, d in graph.encoders.items()}

        self.encoders = saved()
        self._query_encoders = saved()
        """The snapshots' own encoders (queries and the ingest run on different threads)."""
        self._warm_encoders(graph)
        self.build_extra = {k: v for k, v in graph.build.items() if k in ("live", CORRECTED_KEY)}
        """What the map's file records that the builder's snapshots do not: the journal folded
        in, and the last trajectory correction."""
        self.folded_frames = int((graph.build.get("live") or {}).get("frames", 0))
        """Frames of earlier sessions, folded into the map file."""
        config = _build_config(graph)
        if len(graph):
            self.builder = OnlineBuilder.resume(graph, self.encoders, config,
                                                _sequence_entry(self.path, len(graph.sequences)),
                                                encode_inline=False, batch_size=self.batch_size)
        else:
            self.builder = OnlineBuilder(self.encoders, config, self.batch_size,
                                         _sequence_entry(self.path, 0), final=True, encode_inline=False)
        self.builder.sequences[self.builder.session]["name"] = f"{self.name}-live-{self.builder.session}"
        self.seq = 0
        self.intrinsics: Intrinsics | None = None
        self._held: _Held | None = None
        self._held_out_picker: OnlineHeldOut[tuple[bytes | NDArray[np.uint8], dict[str, Any]]] = \
            OnlineHeldOut()
        self._held_out: list[tuple[dict[str, Any], int]] = []
        """This session's journalled held-out frames: record fields and blob offset."""
        self._folded_held_out = {k: v for k, v in graph.extras.items() if k.startswith(HELD_OUT_PREFIX)}
        self._depth_at: dict[int, tuple[int, int]] = {}
        """Journal offset and length of each journalled frame's 16-bit depth PNG."""
        self.scene_voxel: float | None = (graph.build.get("live") or {}).get("scene_cloud")
        self.journal_id = self._replay(graph)
        self.durable_seq = self.seq - 1
        self._publish()

    def _warm_encoders(self, graph: EmbeddingPoseGraph) -> None:
        """Run every encoder once on a blank frame (and a text), so that its runtime session,
        class table and weights load now and not on the first nodes, whose visible latency
        that cold start took past 10 s at 1x (docs/design.md section 25)."""
        if len(graph) and graph.sequences[int(graph.sequence[0])].get("intrinsics"):
            camera = graph.intrinsics(0)
            shape = (camera.height, camera.width, 3)
        else:
            shape = WARM_FRAME_SHAPE
        blank = np.zeros(shape, np.uint8)
        try:
            for encoder in self.encoders.values():
                encoder.encode([blank])
            for encoder in self._query_encoders.values():
                if encoder.supports_text:
                    encoder.encode_text(["warm up"])
        except Exception as exc:  # the first node then pays the cold start, as before
            self.log(f"live map '{self.name}': warming the encoders failed ({exc})")

    def _replay(self, graph: EmbeddingPoseGraph) -> str:
        """Replay the journal into the builder (a torn last record is dropped, said so);
        a journal the map already folded in (a crash during compaction) is removed."""
        folded = (graph.build.get("live") or {}).get("folded")
        records: list[Record] = []
        if self.journal_path.exists():
            records, end, problem = scan(self.journal_path)
            if records and records[0].kind == SESSION and records[0].meta.get("id") == folded:
                self.log(f"{self.journal_path}: already folded into the map; removed")
                remove_journal(self.journal_path)
                records = []
            elif not records or records[0].kind != SESSION:
                raise EpgError("not a live map journal (no session record first)", self.journal_path)
            if problem:
                self.log(f"{self.journal_path}: dropped a torn last record: {problem}")
        self.journal = Journal(self.journal_path, self.fsync, self.fsync_interval_s)
        if records:
            keep = self._whole_prefix(records)
            if keep < len(records):
                lost = [r.meta["seq"] for r in records[keep:] if r.kind == FRAME]
                self.log(f"{self.journal_path}: frames {lost[0]}-{lost[-1]} dropped: their visit's best "
                         f"frame had not been journalled (the {DEFER_S:g} s window)")
                end = records[keep - 1].end
            if problem or keep < len(records):
                self.journal.truncate(end)
            pixels = {r.meta["seq"]: r for r in records[1:keep] if r.kind == PIXELS}
            for record in records[1:keep]:
                if record.kind == FRAME:
                    self._replay_frame(record, pixels.get(record.meta["seq"]))
                elif record.kind == HELD_OUT:
                    self._held_out.append((record.meta, record.blob_offset))
            self.log(f"{self.journal_path}: replayed {self.seq} frames")
            return str(records[0].meta["id"])
        journal_id = secrets.token_hex(8)
        self.journal.append(SESSION, {"id": journal_id, "map": self.name, "session": self.builder.session})
        self.journal.sync(force=True)
        return journal_id

    def _whole_prefix(self, records: list[Record]) -> int:
        """How many records replay to a state whose every needed frame (queued writes, nodes,
        the open visit's best) has its pixels journalled: a crash inside the DEFER_S window
        loses the frames from the first candidate whose pixels were never written."""
        keep = len(records)
        while True:
            saved = {r.meta["seq"] for r in records[1:keep] if r.kind == PIXELS}
            sampler = copy.deepcopy(self.builder.sampler)
            needed: set[int] = set()
            for r in records[1:keep]:
                if r.kind == FRAME:
                    pose = np.asarray(r.meta["pose"], np.float64).reshape(1, 4, 4)
                    needed |= {w.frame for w in sampler.push(pose, [r.meta["stamp"]], [r.meta["seq"]])}
            needed.add(-1 if sampler.open_best_frame is None else sampler.open_best_frame)
            missing = sorted(n for n in needed - saved if n >= 0)
            if not missing:
                return keep
            keep = next(i for i, r in enumerate(records) if r.kind == FRAME and r.meta["seq"] == missing[0])

    def _replay_frame(self, record: Record, pixels: Record | None) -> None:
        meta = record.meta
        frame = self._frame(meta)
        for write in self.builder.add(frame):
            self._held_out_picker.written(write.frame)
        if pixels is not None:
            length = pixels.meta["image"]["length"]
            loader = self._loader(pixels.blob_offset, length)
            self.builder.frames[frame.index] = replace(frame, image_loader=loader)
            if pixels.meta.get("depth"):
                self._depth_at[frame.index] = (pixels.blob_offset + length, pixels.meta["depth"]["length"])
        self.seq = frame.index + 1
        self.intrinsics = frame.intrinsics

    def _frame(self, meta: dict[str, Any]) -> Frame:
        index = int(meta["seq"])
        ext = (meta.get("image") or {}).get("format", "jpg")
        frame_id = f"S{self.builder.session:03d}/{index:06d}.{ext}"
        pose = np.asarray(meta["pose"], np.float64).reshape(4, 4)
        depth = node_depth_path(self.frames_dir / frame_id) if meta.get("depth") else None
        return Frame(index, frame_id, float(meta["stamp"]), pose, Intrinsics.from_dict(meta["intrinsics"]),
                     self.frames_dir / frame_id, depth_path=depth)

    def _loader(self, offset: int, length: int) -> Callable[[], NDArray[np.uint8]]:
        journal = self.journal

        def load() -> NDArray[np.uint8]:
            data = journal.read(offset, length)
            return np.asarray(cv2.cvtColor(decode_image_bytes(data, cv2.IMREAD_COLOR, "journalled image"),
                                           cv2.COLOR_BGR2RGB), np.uint8)

        return load

    # --- ingest --------------------------------------------------------------------------------
    def add(self, colour: bytes | NDArray[np.uint8], pose: ArrayLike, stamp: float,
            **fields: Any) -> FrameAck:
        """One frame (see `LiveFrame` for the fields); its answer."""
        return self.add_many([LiveFrame(colour, pose, stamp, **fields)])[0]

    def add_many(self, frames: Sequence[LiveFrame]) -> list[FrameAck]:
        """A batch of frames in time order, journalled (and synced under the `batch` policy)
        before this returns; LiveBusyError when the encoding queue is full (nothing is taken)."""
        if len(frames) > MAX_BATCH_FRAMES:
            raise EpgError(f"a batch has at most {MAX_BATCH_FRAMES} frames, got {len(frames)}")
        with self._cond:
            if self._closed:
                raise EpgError(f"live map '{self.name}' is closed")
            if self._compacting:
                raise LiveBusyError(f"live map '{self.name}' is being compacted; retry", 1.0)
            if self.queue_depth >= self.queue_limit:
                raise LiveBusyError(f"live map '{self.name}' has {self.queue_depth} nodes waiting for the "
                               "encoders; retry", self.retry_after_s())
            acks = [self._ingest(frame) for frame in frames]
            self._save_held(old_only=True)
            self._sync()
            self._cond.notify_all()
        return acks

    def _sync(self) -> None:
        """Sync the journal per the policy; the durable watermark follows."""
        self.journal.sync()
        if self.journal.synced_size == self.journal.size:
            self.durable_seq = (self._held.first if self._held else self.seq) - 1

    def _save_held(self, old_only: bool = False) -> None:
        """Journal the held candidate's pixels (`old_only`: only once DEFER_S passed)."""
        held = self._held
        if held is None or (old_only and time.monotonic() - held.since < DEFER_S):
            return
        meta = {"seq": held.seq, "image": {"format": held.ext, "length": len(held.image)},
                "depth": {"format": "png16", "length": len(held.depth)} if held.depth else None}
        offset = self.journal.append(PIXELS, meta, held.image + held.depth)
        if held.depth:
            self._depth_at[held.seq] = (offset + len(held.image), len(held.depth))
        frame = self.builder.frames.get(held.seq)
        if frame is not None:
            self.builder.frames[held.seq] = replace(frame, image_loader=self._loader(offset, len(held.image)))
        self._held = None

    def _ingest(self, item: LiveFrame) -> FrameAck:
        pose = _checked_pose(item.pose)
        stamp = float(item.stamp)
        if not math.isfinite(stamp):
            raise EpgError(f"frame {self.seq}: the stamp must be a finite number of seconds")
        last = self.builder.sampler.last_time
        if stamp < last:
            raise EpgError(f"frame {self.seq}: stamp {stamp} is before the previous frame's ({last})")
        intrinsics = item.intrinsics or self.intrinsics
        if intrinsics is None:
            raise EpgError("the first frame of a live session needs its camera intrinsics")
        if self.intrinsics not in (None, intrinsics):
            raise EpgError(f"frame {self.seq}: the intrinsics differ from this session's camera "
                           "(one camera per session; compact and start a new session to change it)")
        self.intrinsics = intrinsics
        action = self._action(pose, stamp)
        meta: dict[str, Any] = {"seq": self.seq, "stamp": stamp, "pose": pose.reshape(-1).tolist(),
                                "intrinsics": intrinsics.to_dict(), "frame_id": item.frame_id}
        image, ext, depth = b"", "jpg", b""
        predicted = self._would_keep(pose)
        if predicted:
            image, ext = _colour_bytes(item.colour, intrinsics, self.seq)
            depth = _depth_bytes(item.depth, item.depth_scale, intrinsics, self.seq)
            meta["image"] = {"format": ext}
            meta["depth"] = bool(depth)
        frame = self._frame(meta)
        writes = self.builder.add(frame)
        now = time.monotonic()
        colour = item.colour
        size = len(colour) if isinstance(colour, bytes) else int(np.asarray(colour).nbytes)
        self._held_out_picker.seen(frame.index, (colour, meta), size)
        for write in writes:
            self._ended_at[write.frame] = now
            self._journal_held_out(write.frame, intrinsics)
        held = self._held
        if held is not None and any(w.frame == held.seq for w in writes):
            self._save_held()
        elif held is not None and self.builder.sampler.open_best_frame != held.seq:
            self._held = None
        kept = self.builder.sampler.open_best_frame == frame.index
        if kept != predicted:
            raise RuntimeError(f"frame {frame.index}: the sampler and its prediction disagree")
        if kept:
            chain = held is not None and self._held is None and not writes
            since, first = (held.since, held.first) if held is not None and chain else (now, frame.index)
            self._held = _Held(frame.index, image, ext, depth, since, first)
            self.builder.frames[frame.index] = replace(frame, image_loader=_memory_loader(image))
        self.journal.append(FRAME, meta)
        self.seq += 1
        return FrameAck(frame.index, action, bool(writes), kept)

    def _journal_held_out(self, node_frame: int, intrinsics: Intrinsics) -> None:
        """Journal the frame halfway between the previous node write and this one (the
        offline build's held-out rule, `OnlineHeldOut`), pixels and pose, for calibration."""
        picked = self._held_out_picker.written(node_frame)
        if picked is None:
            return
        seq, (colour, frame_meta) = picked
        image, ext = _colour_bytes(colour, intrinsics, seq)
        meta = {"seq": seq, "stamp": frame_meta["stamp"], "pose": frame_meta["pose"],
                "image": {"format": ext, "length": len(image)}}
        offset = self.journal.append(HELD_OUT, meta, image)
        self._held_out.append((meta, offset))

    def _would_keep(self, pose: NDArray[np.float64]) -> bool:
        """Whether the sampler will keep this frame as its visit's best (as `push` decides)."""
        sampler = self.builder.sampler
        key = _key(sampler.grid.pose_keys(pose[None])[0])
        if sampler.open_key != key:
            return True
        score = float(sampler.grid.centering_scores(pose[None, :3, 3], pose[None, :3, 2],
                                                    np.asarray([key]))[0])
        return score > sampler.open_best_score

    def _action(self, pose: NDArray[np.float64], stamp: float) -> str:
        sampler = self.builder.sampler
        key = _key(sampler.grid.pose_keys(pose[None])[0])
        if sampler.open_key == key:
            return "visit_extended"
        cell = sampler.cells.get(key)
        if cell is None:
            return "new_cell"
        return "revisit_ignored" if stamp - cell[2] < sampler.min_revisit_s else "revisit"

    @property
    def queue_depth(self) -> int:
        """Nodes waiting for (or in) the encoders."""
        return len(self.builder.pending) + self._in_flight

    def retry_after_s(self) -> float:
        """About when the queue has room again (at the measured encoding rate)."""
        per_node = self.encode_seconds / self.encoded if self.encoded else 0.5
        return float(min(max(per_node * max(self.queue_depth - self.queue_limit // 2, 1), 0.1), 30.0))

    # --- encoding ------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._stop and not self.builder.pending:
                    self._cond.wait(self.fsync_interval_s)
                    self._save_held(old_only=True)
                    self._sync()
                if not self.builder.pending:
                    return
                items = self.builder.pop_pending(self.batch_size)
                self._in_flight = len(items)
            start = time.perf_counter()
            try:
                embeddings = self.builder.encode([p.frame for p in items])
            except Exception as exc:  # a frame that cannot be encoded must not stop the map
                self.error = f"encoding frames {[p.frame.index for p in items]} failed: {exc}"
                self.log(f"live map '{self.name}': {self.error}")
                with self._cond:
                    self._in_flight = 0
                continue
            with self._cond:
                self.encode_seconds += time.perf_counter() - start
                self.builder.store(items, embeddings)
                self.encoded += len(items)
                self._in_flight = 0
                self._publish()
                now = time.monotonic()
                for p in items:
                    ended = self._ended_at.pop(p.write.frame, None)
                    if ended is not None:
                        self.latencies.append(now - ended)
                self._cond.notify_all()

    def _publish(self) -> None:
        graph = self.builder.snapshot()
        graph.build.update(self.build_extra)
        self._search = MapSearch(graph, device=self.device, encoders=self._query_encoders)
        self.version += 1

    def search(self) -> MapSearch:
        """The map as of the last encoded batch (one consistent snapshot)."""
        return self._search

    @property
    def graph(self) -> EmbeddingPoseGraph:
        return self._search.graph

    def wait_encoded(self, timeout_s: float = 60.0) -> bool:
        """Wait until no node waits for its encoders (True) or `timeout_s` passed (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.queue_depth and time.monotonic() < deadline:
                self._cond.wait(min(0.05, max(deadline - time.monotonic(), 0.001)))
            return not self.queue_depth

    def node_image(self, search: MapSearch, node: int) -> NDArray[np.uint8]:
        """RGB pixels of node `node` of snapshot `search` (from the journal or NAME.frames/)."""
        key = _key(search.graph.keys[node])
        with self._cond:
            entry = self.builder.nodes.get(key)
        if entry is None or entry.frame.frame_id != search.graph.frame_paths[node]:
            entry = None
        if entry is None:
            return read_rgb(search.graph.image_path(node))
        return entry.frame.image()

    def status(self) -> LiveStatus:
        """Queue depth, lag and counts (what GET /api/maps/NAME reports as `live`)."""
        with self._cond:
            pending = [self._ended_at[w.frame] for w in self.builder.pending if w.frame in self._ended_at]
            lat = np.asarray(self.latencies, np.float64)
            return {
                "session": self.builder.session, "frames": self.seq, "nodes": len(self.graph),
                "queue_depth": self.queue_depth, "queue_limit": self.queue_limit,
                "lag_s": round(time.monotonic() - min(pending), 3) if pending else 0.0,
                "encoded": self.encoded, "durable_seq": self.durable_seq, "journal_bytes": self.journal.size,
                "durable_bytes": self.journal.synced_size, "fsync": self.fsync,
                "visible_p50_s": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                "visible_p95_s": round(float(np.percentile(lat, 95)), 3) if lat.size else None,
                "error": self.error}

    # --- compaction ----------------------------------------------------------------------------
    def _drain(self) -> None:
        """Stop the worker after it encoded every queued node (the open visit closed first)."""
        with self._cond:
            self._save_held()
            self.journal.sync(force=True)
            self.builder.close_visit()
            self._stop = True
            self._cond.notify_all()
        self._worker.join()

    def compact(self) -> Path:
        """Fold the journal into the map file (atomically) and start a new session on it
        (frames meanwhile get LiveBusyError); with the map's `close_loops` setting, the loops
        the new nodes close are folded into its pose graph and the map corrected by it."""
        self._refold(self._close_loops if (self.build_extra.get("live") or {}).get("close_loops")
                     else lambda folded: None)
        return self.path

    def _close_loops(self, folded: EmbeddingPoseGraph) -> None:
        from epg.tasks.loops import LiveLoops

        if not hasattr(self, "loop_closer"):
            self.loop_closer = LiveLoops(depth_of=lambda graph, node: node_depth(graph.image_path(node)))
        trajectory, found = self.loop_closer.step(folded)
        self.log(f"{self.path}: {sum(c.accepted for c in found)} of {len(found)} candidate loops closed")
        if trajectory is not None:
            fixed, _ = correct_map(folded, trajectory)
            calibrate_and_store(fixed)
            save_map(fixed, self.path)

    def correct(self, trajectory: Trajectory) -> CorrectionReport:
        """Apply SLAM's corrected trajectory (`PUT /api/maps/NAME/trajectory`): the journal is
        folded in, the nodes move with their frames by their stamps (a live map keeps only its
        nodes' pixels, so the correction is `epg correct`'s approximate one), the verdict is
        recalibrated and the corrected map replaces the file atomically; a new session starts
        on it, whose frames are in the corrected frame. A crash leaves the folded map or the
        corrected one."""
        reports: list[CorrectionReport] = []

        def corrected(folded: EmbeddingPoseGraph) -> None:
            fixed, report = correct_map(folded, trajectory)
            calibrate_and_store(fixed)
            save_map(fixed, self.path)
            reports.append(report)
            self.log(f"{self.path}: corrected by {trajectory.source}: {report.nodes_after} nodes "
                     f"(was {report.nodes_before}), {report.not_covered} not covered")

        self._refold(corrected)
        return reports[0]

    def _refold(self, then: Callable[[EmbeddingPoseGraph], None]) -> None:
        """Encode what is queued, fold the journal into the map, run `then` on the folded map
        (as written to the file), and start a new session on the file it leaves (frames
        meanwhile get LiveBusyError)."""
        with self._cond:
            if self._closed:
                raise EpgError(f"live map '{self.name}' is closed")
            if self._compacting:
                raise LiveBusyError(f"live map '{self.name}' is being compacted; retry", 1.0)
            self._compacting = True
        try:
            self._drain()
            folded = self._fold()
            try:
                then(folded)
            finally:
                self._stop = False
                self._open_session()
                self._worker = threading.Thread(target=self._work, name=f"epg-live-{self.name}",
                                                daemon=True)
                self._worker.start()
        finally:
            self._compacting = False

    def _fold(self) -> EmbeddingPoseGraph:
        """Write the session's node images, then the map (profile and verdict stored), then
        drop the journal; a crash between the last two leaves a journal the map names as
        folded, which the next open removes. Returns the map written."""
        with self._cond:
            self._write_node_images()
            graph = self.builder.snapshot()
        graph.build.update(self.build_extra)
        graph.build["live"] = {"folded": self.journal_id, "frames": self.folded_frames + self.seq} | (
            {"scene_cloud": self.scene_voxel} if self.scene_voxel else {}) | (
            {"close_loops": True} if (self.build_extra.get("live") or {}).get("close_loops") else {})
        if self.scene_voxel:
            self._attach_scene_cloud(graph, self.scene_voxel)
        graph.extras.update(self._held_out_extras())
        calibrate_and_store(graph)
        save_map(graph, self.path)
        self.journal.close()
        remove_journal(self.journal_path)
        self.log(f"{self.path}: folded {self.seq} journalled frames; {len(graph)} nodes")
        return graph

    def _write_node_images(self) -> None:
        session = [n for n in self.builder.nodes.values() if n.sequence == self.builder.session]
        for node in session:
            target = self.frames_dir / node.frame.frame_id
            if target.exists():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            rgb = node.frame.image()
            ext = target.suffix
            write_bytes_atomic(target, encode_image(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), ext))
            depth = self._depth_at.get(node.frame.index)
            if depth is not None:
                write_bytes_atomic(node_depth_path(target), self.journal.read(*depth))

    def _held_out_extras(self) -> dict[str, NDArray[Any]]:
        """Up to HELD_OUT_BUNDLES runs of HELD_OUT_WIDTH held-out frames spread over the
        folded sessions' runs and this one's (journalled, encoded now with the ingest's
        localization encoder), as map extras ({} without a localization encoder or a run)."""
        old = self._folded_held_out
        runs: list[tuple[NDArray[np.float64], NDArray[np.int64] | list[tuple[dict[str, Any], int]]]] = []
        if old.get(HELD_OUT_BUNDLE) is not None and old.get(HELD_OUT_EMBEDDING) is not None:
            for b in np.unique(old[HELD_OUT_BUNDLE]).tolist():
                rows = np.flatnonzero(old[HELD_OUT_BUNDLE] == b)
                runs.append((np.asarray(old[HELD_OUT_POSE], np.float64)[rows], rows))
        for start in range(0, len(self._held_out) - HELD_OUT_WIDTH + 1, HELD_OUT_WIDTH):
            chunk = self._held_out[start:start + HELD_OUT_WIDTH]
            poses = np.stack([np.asarray(m["pose"], np.float64).reshape(4, 4) for m, _ in chunk])
            runs.append((poses, chunk))
        if "localization" not in self.encoders or not runs:
            return {}
        chosen = spread_runs(runs, HELD_OUT_BUNDLES)
        vectors = [np.asarray(old[HELD_OUT_EMBEDDING], np.float32)[frames] if isinstance(frames, np.ndarray)
                   else self._encode_held_out(frames) for _, frames in chosen]
        return {HELD_OUT_EMBEDDING: np.concatenate(vectors).astype(np.float16),
                HELD_OUT_POSE: np.concatenate([poses for poses, _ in chosen]),
                HELD_OUT_BUNDLE: np.concatenate([np.full(len(poses), b, np.int32)
                                                 for b, (poses, _) in enumerate(chosen)])}

    def _encode_held_out(self, chunk: list[tuple[dict[str, Any], int]]) -> NDArray[np.float32]:
        images = [self._loader(offset, meta["image"]["length"])() for meta, offset in chunk]
        return np.asarray(self.encoders["localization"].encode(images), np.float32)

    def _attach_scene_cloud(self, graph: EmbeddingPoseGraph, voxel: float) -> None:
        """The nodes' depth images (every session's, in NAME.frames/) fused into the map's
        scene cloud; the map keeps none when no node has depth."""
        def frames() -> Iterator[tuple[Frame, NDArray[np.float32] | None]]:
            for node in range(len(graph)):
                depth = node_depth_path(graph.image_path(node))
                if depth.is_file():
                    frame = Frame(int(graph.frame_index[node]), graph.frame_paths[node],
                                  float(graph.timestamps[node]), graph.poses[node], graph.intrinsics(node),
                                  graph.image_path(node), depth_path=depth)
                    yield frame, frame.depth()

        cloud = fuse_depth_frames(frames(), voxel, min_frames=1, what=f"node depth images of {self.name}")
        if cloud is not None:
            attach_scene_cloud(graph, cloud)

    def close(self, compact: bool = True) -> None:
        """Encode what is queued, fold the journal into the map (`compact`) and release it."""
        if self._closed:
            return
        self._closed = True
        self._drain()
        try:
            if compact and self.seq:
                self._fold()
            else:
                self.journal.close()
        finally:
            self._release_lock()

    def __enter__(self) -> LiveMap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def node_depth_path(image: Path) -> Path:
    """Where a live map keeps a node's 16-bit millimetre depth PNG: beside its image."""
    return image.with_name(image.stem + ".depth.png")


def node_depth(image: Path) -> NDArray[np.float32] | None:
    """A live map node's depth in metres (None when it was sent without one)."""
    path = node_depth_path(image)
    return read_depth(path, 0.001) if path.is_file() else None


def compact_live_map(path: str | Path, log: Callable[[str], None] | None = None) -> bool:
    """What `epg compact DIR/NAME.epg` does: fold NAME.journal into the map; False (nothing
    done) when there is no journal."""
    if not live_paths(path)[1].exists():
        if not Path(path).is_file():
            raise EpgError("no such map", path)
        return False
    LiveMap(path, log=log).close(compact=True)
    return True


def _memory_loader(data: bytes) -> Callable[[], NDArray[np.uint8]]:
    def load() -> NDArray[np.uint8]:
        return np.asarray(cv2.cvtColor(decode_image_bytes(data, cv2.IMREAD_COLOR, "colour image"),
                                       cv2.COLOR_BGR2RGB), np.uint8)

    return load


def _key(row: ArrayLike) -> Key:
    a, b, c, d, e = (int(v) for v in np.asarray(row).reshape(5))
    return (a, b, c, d, e)


def _checked_pose(pose: ArrayLike) -> NDArray[np.float64]:
    try:
        T = np.asarray(pose, dtype=np.float64).reshape(4, 4)
    except (ValueError, TypeError):
        raise EpgError("a pose must be a 4x4 matrix (or position + quaternion)") from None
    if not np.isfinite(T).all():
        raise EpgError("the pose has non-finite values")
    problem = pose_problems(T[None])[0]
    if problem:
        raise EpgError(f"the pose is not a rigid transform: {problem}")
    return T


def _colour_bytes(colour: bytes | NDArray[np.uint8], intrinsics: Intrinsics, seq: int) -> tuple[bytes, str]:
    """The bytes journalled for a kept frame's colour image and their format (JPEG/PNG as
    sent, an array as PNG); its size must be the intrinsics'."""
    if isinstance(colour, bytes | bytearray | memoryview):
        data = bytes(colour)
        image = decode_image_bytes(data, cv2.IMREAD_COLOR, f"colour image of frame {seq}")
        ext = "png" if data[:4] == b"\x89PNG" else "jpg"
    else:
        image = np.asarray(colour)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise EpgError(f"frame {seq}: a raw colour image must be RGB uint8 [H, W, 3], got "
                           f"{image.dtype} {list(image.shape)}")
        bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        data, ext = encode_image(bgr, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]), "png"
    if image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise EpgError(f"frame {seq}: the image is {image.shape[1]}x{image.shape[0]} but the camera is "
                       f"{intrinsics.width}x{intrinsics.height}")
    return data, ext


def _depth_bytes(depth: bytes | NDArray[Any] | None, scale: float, intrinsics: Intrinsics, seq: int) -> bytes:
    """A kept frame's depth as a 16-bit millimetre PNG (b'' without depth)."""
    if depth is None:
        return b""
    if isinstance(depth, bytes | bytearray | memoryview):
        raw = decode_image_bytes(bytes(depth), cv2.IMREAD_UNCHANGED, f"depth of frame {seq}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise EpgError(f"frame {seq}: depth must be a one-channel 16-bit PNG")
        metres = raw.astype(np.float32) * np.float32(scale)
    else:
        metres = np.asarray(depth, np.float32)
        if metres.ndim != 2:
            raise EpgError(f"frame {seq}: depth must be [H, W] metres")
    if metres.shape != (intrinsics.height, intrinsics.width):
        raise EpgError(f"frame {seq}: depth is {metres.shape[1]}x{metres.shape[0]}, the camera "
                       f"{intrinsics.width}x{intrinsics.height}")
    mm = np.where(np.isfinite(metres) & (metres > 0), np.clip(metres * 1000.0 + 0.5, 0, 65535), 0)
    return encode_image(mm.astype(np.uint16), ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])
