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
import os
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
from epg.geometry.camera import Intrinsics, focal_problem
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
from epg.graph.storage import load_map, read_header, save_map
from epg.io.atomic import write_bytes_atomic
from epg.io.filestamp import FileStamp
from epg.io.images import decode_image_bytes, encode_image, millimetre_png
from epg.io.journal import (
    FsyncPolicy,
    Journal,
    JournalScan,
    Record,
    read_journal,
    remove_journal,
    rewrite_journal,
)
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
MILLIMETRES = 0.001
"""The depth scale of the 16-bit PNGs a live map journals (and of most RGB-D cameras)."""
WARM_FRAME_SHAPE = (480, 640, 3)
"""The blank frame the encoders are warmed on when the map has no camera yet (VGA)."""


class MapChangedError(EpgError):
    """The map file changed on disk since the live map read or wrote it: it is not overwritten."""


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
        self.damage: str | None = None
        """What a damaged journal lost when the map opened (None: nothing)."""
        self._failed: str | None = None
        """Why the map takes no more frames (its journal could not be written)."""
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
        stamp = FileStamp.of(self.path)
        graph = load_map(self.path, mmap=False, verify=True)
        self.file_stamp, self.file_at = stamp or FileStamp(0, 0, 0, 0, 0), time.time()
        """The file as this live map last read or wrote it: a copy over it is noticed."""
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
        """Replay the journal into the builder (a torn last record is dropped, said so; a
        damaged record in the middle is skipped and the journal rewritten without it, the
        damaged file kept aside); a journal the map already folded in (a crash during
        compaction) is removed."""
        folded = (graph.build.get("live") or {}).get("folded")
        records: list[Record] = []
        if self.journal_path.exists() or self.journal_path.is_symlink():
            if not self.journal_path.is_file():
                raise EpgError("the journal is not a regular file", self.journal_path)
            found = read_journal(self.journal_path)
            records = found.records
            if records and records[0].kind == SESSION and records[0].meta.get("id") == folded:
                self.log(f"{self.journal_path}: already folded into the map; removed")
                remove_journal(self.journal_path)
                records = []
            elif not records or records[0].kind != SESSION:
                damage = f"; {found.problem()}" if found.problem() else ""
                raise EpgError(f"not a live map journal (no whole session record first{damage}); it is "
                               "kept as it is", self.journal_path)
            else:
                self._check_journal_base(records[0], folded)
                records = self._recovered(found)
        self.journal = Journal(self.journal_path, self.fsync, self.fsync_interval_s)
        if records:
            pixels = {r.meta["seq"]: r for r in records[1:] if r.kind == PIXELS}
            for record in records[1:]:
                if record.kind == FRAME:
                    self._replay_frame(record, pixels.get(record.meta["seq"]))
                elif record.kind == HELD_OUT:
                    self._held_out.append((record.meta, record.blob_offset))
            self.log(f"{self.journal_path}: replayed {self.seq} frames")
            return str(records[0].meta["id"])
        journal_id = secrets.token_hex(8)
        self.journal.append(SESSION, {"id": journal_id, "map": self.name, "session": self.builder.session,
                                      "base": folded})
        self.journal.sync(force=True)
        return journal_id

    def _check_journal_base(self, session: Record, folded: str | None) -> None:
        """A journal started on another version of the map file (one copied over it) must not
        be replayed onto this one."""
        if "base" in session.meta and session.meta["base"] != folded:
            raise EpgError(f"the journal was started on another version of {self.path.name} (it follows "
                           f"journal {session.meta['base']}, the map file has folded {folded}); it is "
                           "kept as it is: put the map file it belongs to back, or move the journal away",
                           self.journal_path)

    def _recovered(self, found: JournalScan) -> list[Record]:
        """The records to replay: a torn tail and the frames from the first one whose needed
        pixels never reached the journal (the DEFER_S window) are cut off; a damaged stretch in
        the middle costs its own records and the frames whose pixels it held, and the journal is
        rewritten without them (the damaged file kept aside as NAME.journal.damaged-STAMP)."""
        records, lost = self._replayable(found.records)
        if lost:
            self.log(f"{self.journal_path}: frames {_ranges(lost)} dropped: their visit's best frame's "
                     f"pixels are not in the journal (the {DEFER_S:g} s window, or damage)")
        if found.skipped or records != found.records[:len(records)]:
            aside = _unused(self.journal_path.with_name(f"{self.journal_path.name}.damaged-"
                                                        f"{int(time.time())}"))
            os.replace(self.journal_path, aside)
            seqs = {r.meta["seq"] for r in found.records if r.kind == FRAME}
            gone = sorted(set(range(max(seqs, default=-1) + 1)) - seqs)
            self.log(f"{self.journal_path}: skipped {found.problem()}"
                     + (f" (frames {_ranges(gone)} with them)" if gone else "")
                     + f"; the damaged journal is kept as {aside.name}")
            self.damage = found.problem()
            rewrite_journal(aside, self.journal_path, records)
            return read_journal(self.journal_path).records
        if found.tail:
            self.log(f"{self.journal_path}: dropped a torn last record: {found.tail}")
        if found.tail or len(records) < len(found.records):
            with open(self.journal_path, "r+b") as f:
                f.truncate(records[-1].end)
                os.fsync(f.fileno())
        return records

    def _replayable(self, records: list[Record]) -> tuple[list[Record], list[int]]:
        """Records that replay to a state whose every needed frame (queued writes, nodes, the
        open visit's best) has its pixels journalled, and the frames left out. A needed frame
        without pixels after every pixels record is the DEFER_S window of a crash: the frames
        from it on are cut off. One before is damage (its pixels record was lost): it is left
        out alone, and the sampler run again without it."""
        lost: list[int] = []
        while True:
            saved = {r.meta["seq"] for r in records[1:] if r.kind == PIXELS}
            sampler = copy.deepcopy(self.builder.sampler)
            needed: set[int] = set()
            for r in records[1:]:
                if r.kind == FRAME:
                    pose = np.asarray(r.meta["pose"], np.float64).reshape(1, 4, 4)
                    needed |= {w.frame for w in sampler.push(pose, [r.meta["stamp"]], [r.meta["seq"]])}
            needed.add(-1 if sampler.open_best_frame is None else sampler.open_best_frame)
            missing = {n for n in needed - saved if n >= 0}
            if not missing:
                return records, sorted(lost)
            damaged = {n for n in missing if n < max(saved, default=-1)}
            if damaged:
                lost += sorted(damaged)
                records = [r for r in records if not (r.kind == FRAME and r.meta["seq"] in damaged)]
                continue
            cut = next(i for i, r in enumerate(records) if r.kind == FRAME and r.meta["seq"] == min(missing))
            lost += [r.meta["seq"] for r in records[cut:] if r.kind == FRAME]
            records = records[:cut]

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
        before this returns. All or nothing: every frame is checked first (`check_live_frame`:
        pose, stamp, camera, pixels and depth decoded), and a frame that fails refuses the
        whole batch with an EpgError naming it, having changed nothing; LiveBusyError when the
        encoding queue is full (nothing is taken either)."""
        if len(frames) > MAX_BATCH_FRAMES:
            raise EpgError(f"a batch has at most {MAX_BATCH_FRAMES} frames, got {len(frames)}")
        with self._cond:
            if self._closed:
                raise EpgError(f"live map '{self.name}' is closed")
            if self._failed:
                raise EpgError(f"live map '{self.name}' takes no frames: {self._failed}")
            if self._compacting:
                raise LiveBusyError(f"live map '{self.name}' is being compacted; retry", 1.0)
            if self.queue_depth >= self.queue_limit:
                raise LiveBusyError(f"live map '{self.name}' has {self.queue_depth} nodes waiting for the "
                               "encoders; retry", self.retry_after_s())
            checked = self._check_batch(frames)
            try:
                acks = [self._ingest(frame) for frame in checked]
                self._save_held(old_only=True)
                self._sync()
            except Exception as exc:  # the journal cannot be written: memory and disk would part
                self._failed = f"{exc} (the journal on disk is the truth: reopen the map to replay it)"
                self.error = self._failed
                raise
            self._cond.notify_all()
        return acks

    def _check_batch(self, frames: Sequence[LiveFrame]) -> list[CheckedFrame]:
        """Every frame of a batch checked against the session (its camera, its last stamp) and
        the frames before it in the batch; nothing changes."""
        camera, last = self.intrinsics, self.builder.sampler.last_time
        checked = []
        for i, frame in enumerate(frames):
            item = check_live_frame(frame, camera, last, self.seq + i)
            camera, last = item.intrinsics, item.stamp
            checked.append(item)
        return checked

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

    def _ingest(self, item: CheckedFrame) -> FrameAck:
        """One checked frame into the sampler and the journal (nothing here refuses it)."""
        pose, stamp, intrinsics = item.pose, item.stamp, item.intrinsics
        self.intrinsics = intrinsics
        action = self._action(pose, stamp)
        meta: dict[str, Any] = {"seq": self.seq, "stamp": stamp, "pose": pose.reshape(-1).tolist(),
                                "intrinsics": intrinsics.to_dict(), "frame_id": item.frame.frame_id}
        image, ext, depth = b"", "jpg", b""
        predicted = self._would_keep(pose)
        if predicted:
            image, ext = _colour_bytes(item.frame.colour)
            depth = _depth_bytes(item.frame.depth, item.frame.depth_scale, self.seq)
            meta["image"] = {"format": ext}
            meta["depth"] = bool(depth)
        frame = self._frame(meta)
        writes = self.builder.add(frame)
        now = time.monotonic()
        colour = item.frame.colour
        size = len(colour) if isinstance(colour, bytes) else int(np.asarray(colour).nbytes)
        self._held_out_picker.seen(frame.index, (colour, meta), size)
        for write in writes:
            self._ended_at[write.frame] = now
            self._journal_held_out(write.frame)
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

    def _journal_held_out(self, node_frame: int) -> None:
        """Journal the frame halfway between the previous node write and this one (the
        offline build's held-out rule, `OnlineHeldOut`), pixels and pose, for calibration;
        the last visit's write, flushed when the session drains, picks one too."""
        picked = self._held_out_picker.written(node_frame)
        if picked is None or self.intrinsics is None:
            return
        seq, (colour, frame_meta) = picked
        image, ext = _colour_bytes(colour)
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
            for write in self.builder.close_visit():
                self._journal_held_out(write.frame)
            self.journal.sync(force=True)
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
        self._check_trajectory(trajectory)

        def corrected(folded: EmbeddingPoseGraph) -> None:
            fixed, report = _kept_extras(folded, *correct_map(folded, trajectory))
            calibrate_and_store(fixed)
            self._save(fixed)
            reports.append(report)
            self.log(f"{self.path}: corrected by {trajectory.source}: {report.nodes_after} nodes "
                     f"(was {report.nodes_before}), {report.not_covered} not covered")

        self._refold(corrected)
        return reports[0]

    def _check_trajectory(self, trajectory: Trajectory) -> None:
        """Refuse a trajectory before anything is folded: poses that are not finite rigid
        transforms, or a correction `correct_map` refuses on the map as it is now (the nodes
        encoded so far)."""
        finite = [bool(np.isfinite(pose).all()) for pose in trajectory.poses]
        with np.errstate(over="ignore", invalid="ignore"):
            rigid = pose_problems(trajectory.poses)
        problems = [p if ok else "not finite" for p, ok in zip(rigid, finite)]
        bad = next((i for i, problem in enumerate(problems) if problem), None)
        if bad is not None:
            raise EpgError(f"pose {bad} of the trajectory is not a rigid transform: {problems[bad]}",
                           trajectory.source)
        snapshot = self.graph
        if len(snapshot):
            correct_map(snapshot, trajectory)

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
        self._save(graph)
        self.journal.close()
        remove_journal(self.journal_path)
        self.log(f"{self.path}: folded {self.seq} journalled frames; {len(graph)} nodes")
        return graph

    def _save(self, graph: EmbeddingPoseGraph) -> None:
        """Write the map file atomically, unless it changed on disk since this live map read or
        wrote it (a file copied over it): then MapChangedError, the file and the journal kept,
        and the map takes no more frames."""
        changed = self.file_stamp.changes(FileStamp.of(self.path))
        if changed:
            self._failed = self.error = (
                f"{self.path}: the map file changed on disk since this live map read or wrote it "
                f"({', '.join(changed)}); not overwritten, the journal {self.journal_path.name} is kept "
                "(move the new file away and restart, or serve it under another name)")
            raise MapChangedError(self._failed)
        save_map(graph, self.path)
        self.file_stamp, self.file_at = FileStamp.of(self.path) or self.file_stamp, time.time()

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


def _kept_extras(folded: EmbeddingPoseGraph, fixed: EmbeddingPoseGraph, report: CorrectionReport
                 ) -> tuple[EmbeddingPoseGraph, CorrectionReport]:
    """A correction that moved no node (an identity trajectory) keeps what `correct_map`
    drops as no longer in the map's frame: the held-out runs, the scene cloud, the indexes."""
    same = len(fixed) == len(folded) and np.allclose(fixed.poses, folded.poses, rtol=0, atol=1e-9)
    if not same or not report.dropped_extras:
        return fixed, report
    fixed.extras.update({k: folded.extras[k] for k in report.dropped_extras})
    report = replace(report, dropped_extras=[])
    fixed.build[CORRECTED_KEY] = report.to_dict()
    return fixed, report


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
    _, meta, _ = read_header(path)
    if not isinstance(meta.get("build"), dict) or "live" not in meta["build"]:
        raise EpgError("not a live map (no build.live record: made by 'epg build', not a live map)", path)
    journal = live_paths(path)[1]
    if not journal.exists() and not journal.is_symlink():
        return False
    LiveMap(path, log=log).close(compact=True)
    return True


def _unused(path: Path) -> Path:
    """`path`, or `path`-1, -2, ... : the first that does not exist (an earlier copy is kept)."""
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}-{n}")
    return candidate


def _ranges(numbers: list[int]) -> str:
    """`3-7, 12` for [3, 4, 5, 6, 7, 12]."""
    parts: list[str] = []
    for n in numbers:
        if parts and n == int(parts[-1].split("-")[-1]) + 1:
            parts[-1] = f"{parts[-1].split('-')[0]}-{n}"
        else:
            parts.append(str(n))
    return ", ".join(parts)


def _memory_loader(data: bytes) -> Callable[[], NDArray[np.uint8]]:
    def load() -> NDArray[np.uint8]:
        return np.asarray(cv2.cvtColor(decode_image_bytes(data, cv2.IMREAD_COLOR, "colour image"),
                                       cv2.COLOR_BGR2RGB), np.uint8)

    return load


def _key(row: ArrayLike) -> Key:
    a, b, c, d, e = (int(v) for v in np.asarray(row).reshape(5))
    return (a, b, c, d, e)


@dataclass(frozen=True)
class CheckedFrame:
    """A frame `check_live_frame` passed: its pose, stamp and camera as numbers, the frame as sent."""

    frame: LiveFrame
    pose: NDArray[np.float64]
    stamp: float
    intrinsics: Intrinsics


def check_live_frame(frame: LiveFrame, camera: Intrinsics | None, after: float, seq: int) -> CheckedFrame:
    """Frame `seq` checked whole before anything takes it (every feed's one rule: HTTP, ROS 2,
    Python): a rigid finite pose, a stamp in `checks.STAMP_RANGE_S` and not before `after`, a
    plausible camera (`focal_problem`, the readers' rule) that is the session's `camera` when
    it has one, colour pixels that decode to the camera's size, and depth that decodes to it.
    An EpgError naming the frame otherwise."""
    pose = _checked_pose(frame.pose, seq)
    stamp = checks.stamp(f"frame {seq}: stamp", frame.stamp)
    if stamp < after:
        raise EpgError(f"frame {seq}: stamp {stamp} is before the previous frame's ({after})")
    intrinsics = _checked_camera(frame.intrinsics, camera, seq)
    checks.in_range(f"frame {seq}: depth_scale", frame.depth_scale, 0.0, 1.0, low_open=True)
    if frame.frame_id is not None and not isinstance(frame.frame_id, str):
        raise EpgError(f"frame {seq}: frame_id must be a string")
    size = _colour_size(frame.colour, seq)
    if size != (intrinsics.width, intrinsics.height):
        raise EpgError(f"frame {seq}: the image is {size[0]}x{size[1]} but the camera is "
                       f"{intrinsics.width}x{intrinsics.height}")
    metres = _depth_metres(frame.depth, frame.depth_scale, seq)
    if metres is not None and metres.shape != (intrinsics.height, intrinsics.width):
        raise EpgError(f"frame {seq}: depth is {metres.shape[1]}x{metres.shape[0]}, the camera "
                       f"{intrinsics.width}x{intrinsics.height}")
    return CheckedFrame(frame, pose, stamp, intrinsics)


def _checked_camera(given: Intrinsics | None, camera: Intrinsics | None, seq: int) -> Intrinsics:
    intrinsics = given or camera
    if intrinsics is None:
        raise EpgError("the first frame of a live session needs its camera intrinsics")
    if not isinstance(intrinsics, Intrinsics):
        raise EpgError(f"frame {seq}: intrinsics must be an Intrinsics, got {type(intrinsics).__name__}")
    i = intrinsics
    problem = focal_problem(i.fx, i.fy, i.cx, i.cy, i.width, i.height)
    if problem:
        raise EpgError(f"frame {seq}: the camera is not plausible: {problem}")
    if camera not in (None, intrinsics):
        raise EpgError(f"frame {seq}: the intrinsics differ from this session's camera "
                       "(one camera per session; compact and start a new session to change it)")
    return intrinsics


def _checked_pose(pose: ArrayLike, seq: int) -> NDArray[np.float64]:
    try:
        T = np.asarray(pose, dtype=np.float64).reshape(4, 4)
    except (ValueError, TypeError):
        raise EpgError(f"frame {seq}: a pose must be a 4x4 matrix (or position + quaternion)") from None
    if not np.isfinite(T).all():
        raise EpgError(f"frame {seq}: the pose has non-finite values")
    with np.errstate(over="ignore", invalid="ignore"):
        problem = pose_problems(T[None])[0]
    if problem:
        raise EpgError(f"frame {seq}: the pose is not a rigid transform: {problem}")
    return T


def _colour_size(colour: bytes | NDArray[np.uint8], seq: int) -> tuple[int, int]:
    """Width and height of a frame's colour image, decoded whole (bytes) or checked (an array)."""
    if isinstance(colour, bytes | bytearray | memoryview):
        image = decode_image_bytes(bytes(colour), cv2.IMREAD_COLOR, f"colour image of frame {seq}")
    else:
        image = np.asarray(colour)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise EpgError(f"frame {seq}: a raw colour image must be RGB uint8 [H, W, 3], got "
                           f"{image.dtype} {list(image.shape)}")
    return int(image.shape[1]), int(image.shape[0])


def _colour_bytes(colour: bytes | NDArray[np.uint8]) -> tuple[bytes, str]:
    """The bytes journalled for a checked frame's colour image and their format (JPEG/PNG as
    sent, an array as PNG)."""
    if isinstance(colour, bytes | bytearray | memoryview):
        data = bytes(colour)
        return data, "png" if data[:4] == b"\x89PNG" else "jpg"
    bgr = cv2.cvtColor(np.asarray(colour), cv2.COLOR_RGB2BGR)
    return encode_image(bgr, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]), "png"


def _depth_metres(depth: bytes | NDArray[Any] | None, scale: float, seq: int) -> NDArray[np.float32] | None:
    """A frame's depth in metres [H, W] (None without depth), decoded and checked."""
    if depth is None:
        return None
    if isinstance(depth, bytes | bytearray | memoryview):
        raw = decode_image_bytes(bytes(depth), cv2.IMREAD_UNCHANGED, f"depth of frame {seq}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise EpgError(f"frame {seq}: depth must be a one-channel 16-bit PNG")
        return raw.astype(np.float32) * np.float32(scale)
    try:
        metres = np.asarray(depth, np.float32)
    except (ValueError, TypeError):
        raise EpgError(f"frame {seq}: depth must be [H, W] metres") from None
    if metres.ndim != 2:
        raise EpgError(f"frame {seq}: depth must be [H, W] metres")
    return metres


def _depth_bytes(depth: bytes | NDArray[Any] | None, scale: float, seq: int) -> bytes:
    """A checked frame's depth as a 16-bit millimetre PNG (b'' without depth): a millimetre
    PNG as sent (checked already), anything else converted."""
    if isinstance(depth, bytes | bytearray | memoryview) and scale == MILLIMETRES:
        return bytes(depth)
    metres = _depth_metres(depth, scale, seq)
    return b"" if metres is None else millimetre_png(metres)
