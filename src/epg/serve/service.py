"""The maps a server answers from, each loaded once with its encoders and indexes warm.

A request only encodes its query and searches: `MapSearch` keeps the encoders, the FAISS
indexes and (for ICP) the preprocessed scene cloud. Each map computes on its own one-thread
executor (`MapService.call`): the encoders and caches are not shared between threads, requests
to one map take turns without holding a server thread while they wait, and a slow map (ICP)
never starves the other maps or the endpoints that only read.

A served map is read into memory, not memory-mapped: a file copied over it (same inode;
smaller: SIGBUS, larger: wrong offsets) cannot reach the server. The file's identity (device,
inode, size, mtime, ctime) is kept from load time: `/api/maps` says when the file changed
(`stale`), the server keeps answering from what it loaded, and `reload` (POST
/api/maps/NAME/reload, SIGHUP) swaps in the new file, whole or not at all.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.data.frame import depth_in_metres
from epg.errors import EpgError, MapFileError
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import SCENE_POINTS_KEY
from epg.graph.storage import load_map
from epg.io.images import decode_image_bytes, read_image_file
from epg.tasks.locate import scene_refiner
from epg.tasks.query import MapSearch
from epg.tasks.verdict import map_thresholds

THUMBNAIL_SIZES = (16, 1024)
"""Smallest and largest thumbnail side (pixels) a request may ask for."""
THUMBNAIL_CACHE = 1024
JPEG_QUALITY = 85
MAX_QUEUED = 64
"""Requests one map may have waiting for its executor; more get 503 (busy) at once."""
T = TypeVar("T")


class NotFoundError(EpgError):
    """An unknown map, node or image (HTTP 404)."""


class BusyError(EpgError):
    """A map has MAX_QUEUED requests waiting (HTTP 503)."""


@dataclass(frozen=True)
class FileStamp:
    """What identifies a file's content without reading it: a change to any field means the
    file on disk is no longer the one loaded (ctime catches a copy that keeps the mtime)."""

    device: int
    inode: int
    size: int
    mtime_ns: int
    ctime_ns: int

    @classmethod
    def of(cls, path: Path) -> FileStamp | None:
        try:
            st = os.stat(path)
        except OSError:
            return None
        return cls(st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)

    def changes(self, now: FileStamp | None) -> list[str]:
        """What differs in `now` (["missing"] when the file is gone)."""
        if now is None:
            return ["missing"]
        changed = []
        if (now.device, now.inode) != (self.device, self.inode):
            changed.append("inode")
        if now.size != self.size:
            changed.append("size")
        if now.mtime_ns != self.mtime_ns:
            changed.append("mtime")
        if not changed and now.ctime_ns != self.ctime_ns:
            changed.append("ctime")
        return changed


def read_map_whole(path: Path) -> tuple[EmbeddingPoseGraph, FileStamp]:
    """The map at `path` read into memory, and the stamp of the file it was read from; a file
    that changed while it was read is refused (it could mix two versions)."""
    before = FileStamp.of(path)
    if before is None:
        raise MapFileError("map file is missing", path)
    graph = load_map(path, mmap=False)
    if before.changes(FileStamp.of(path)):
        raise MapFileError("the map file changed while it was read; try again", path)
    return graph, before


@dataclass
class ServedMap:
    """One map as served: its search state, the stamp of the file it was read from, and the
    one-thread executor its requests compute on."""

    name: str
    path: Path
    search: MapSearch
    stamp: FileStamp
    loaded_at: float = field(default_factory=time.time)
    lock: threading.Lock = field(default_factory=threading.Lock)
    executor: ThreadPoolExecutor = field(init=False)
    queued: int = 0
    _refiner: Any = None

    def __post_init__(self) -> None:
        self.executor = ThreadPoolExecutor(1, thread_name_prefix=f"epg-map-{self.name}")

    @property
    def graph(self) -> Any:
        return self.search.graph

    @property
    def scene_cloud(self) -> bool:
        """Whether the map stores a scene cloud (ICP is possible)."""
        return SCENE_POINTS_KEY in self.graph.extras

    def refiner(self) -> Any:
        """The ICP refiner on the map's scene cloud (prepared at warm-up)."""
        if self._refiner is None:
            self._refiner = scene_refiner(self.graph)
        return self._refiner

    def check_node(self, node: int) -> int:
        if not 0 <= node < len(self.graph):
            raise NotFoundError(f"map '{self.name}' has no node {node} (nodes 0..{len(self.graph) - 1})")
        return node

    def changes(self) -> list[str]:
        """How the file on disk differs from the one loaded (empty: the same)."""
        return self.stamp.changes(FileStamp.of(self.path))

    def entry(self) -> dict[str, Any]:
        changed = self.changes()
        loaded = datetime.fromtimestamp(self.loaded_at, timezone.utc).isoformat(timespec="seconds")
        return {"name": self.name, "nodes": len(self.graph), "file": str(self.path),
                "encoders": {m: d["name"] for m, d in self.graph.encoders.items()},
                "scene_cloud": self.scene_cloud, "file_bytes": self.stamp.size, "loaded_at": loaded,
                "stale": bool(changed), "changed": changed}


def parse_map_specs(specs: list[str]) -> dict[str, Path]:
    """`PATH` or `NAME=PATH` arguments -> {name: path}; a map's default name is its file stem."""
    maps: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            name, path = Path(spec).stem, spec
        if not name or not path:
            raise EpgError(f"'{spec}' is not PATH or NAME=PATH")
        if name in maps:
            raise EpgError(f"two maps are named '{name}'; name them with NAME=PATH")
        maps[name] = Path(path)
    return maps


class MapService:
    """Named maps, loaded once (`warm`: encoders, indexes, the verdict's calibration, the ICP
    refiner and one dummy query each, so the first request is as fast as the next)."""

    def __init__(self, maps: Mapping[str, str | Path], device: str | None = None, warm: bool = True) -> None:
        if not maps:
            raise EpgError("no map to serve")
        self.device = device
        self.warm_maps = warm
        self.maps: dict[str, ServedMap] = {}
        for name, path in maps.items():
            self.maps[name] = self.load(name, Path(path))
        self._thumbnails: OrderedDict[tuple[str, float, int, int], bytes] = OrderedDict()
        self._thumb_lock = threading.Lock()
        self._reload_lock = threading.Lock()

    def load(self, name: str, path: Path) -> ServedMap:
        """Map `name` read whole from `path` (warm unless the service was made with warm=False)."""
        graph, stamp = read_map_whole(path)
        served = ServedMap(name, path, MapSearch(graph, device=self.device), stamp)
        if self.warm_maps:
            self.warm(served)
        return served

    @staticmethod
    def warm(served: ServedMap) -> None:
        search = served.search
        for modality in served.graph.embeddings:
            search.index(modality)
            encoder = search.encoder(modality)
            if modality == "semantic" and encoder.supports_text:
                search.text("warm up", 1)
            if modality == "localization":
                intr = served.graph.intrinsics(0) if len(served.graph) else None
                shape = (intr.height, intr.width, 3) if intr else (240, 320, 3)
                search.image(np.zeros(shape, np.uint8), 1)
        map_thresholds(served.graph)
        if SCENE_POINTS_KEY in served.graph.extras:
            served.refiner()

    def get(self, name: str | None) -> ServedMap:
        """The map called `name` (None: the first one served)."""
        if name is None:
            return next(iter(self.maps.values()))
        if name not in self.maps:
            raise NotFoundError(f"no map named '{name}' (serving: {', '.join(self.maps)})")
        return self.maps[name]

    @contextmanager
    def use(self, name: str | None) -> Iterator[ServedMap]:
        """The map, locked for one computation (uncontended on the map's executor, where
        `call` runs work; a caller on another thread waits its turn)."""
        served = self.get(name)
        with served.lock:
            yield served

    async def call(self, name: str | None, work: Callable[[], T]) -> T:
        """`work()` on map `name`'s executor: requests to one map take turns, each map has its
        own turn, and a waiting request holds no server thread. BusyError (503) when MAX_QUEUED
        requests already wait for this map."""
        served = self.get(name)
        if served.queued >= MAX_QUEUED:
            raise BusyError(f"map '{served.name}' is busy ({served.queued} requests waiting); try again")
        served.queued += 1
        try:
            return await asyncio.get_running_loop().run_in_executor(served.executor, work)
        finally:
            served.queued -= 1

    def reload(self, name: str) -> ServedMap:
        """Map `name` read again from its file and warmed, then swapped in whole; requests
        already running finish on the old map. A file that does not load (MapFileError) leaves
        the old map served."""
        with self._reload_lock:
            old = self.get(name)
            new = self.load(name, old.path)
            self.maps[name] = new
            old.executor.shutdown(wait=False)
            return new

    def reload_changed(self) -> dict[str, str]:
        """Reload every map whose file changed (what SIGHUP does): name -> 'reloaded',
        'unchanged' or why the loaded map was kept."""
        results: dict[str, str] = {}
        for name in list(self.maps):
            if not self.maps[name].changes():
                results[name] = "unchanged"
                continue
            try:
                self.reload(name)
                results[name] = "reloaded"
            except EpgError as exc:
                results[name] = f"kept the loaded map ({exc})"
        return results

    def thumbnail(self, name: str, node: int, size: int) -> bytes:
        """A JPEG of node `node`'s frame, longest side `size` (cached). The file is the one the
        map stores for that node; nothing of the request but the node id picks it."""
        served = self.get(name)
        served.check_node(node)
        lo, hi = THUMBNAIL_SIZES
        if not lo <= size <= hi:
            raise EpgError(f"size must be between {lo} and {hi} pixels, got {size}")
        key = (name, served.loaded_at, node, size)
        with self._thumb_lock:
            if key in self._thumbnails:
                self._thumbnails.move_to_end(key)
                return self._thumbnails[key]
        try:
            image = read_image_file(served.search.image_path(node))
        except EpgError as exc:
            reason = str(exc).rsplit(": ", 1)[-1]
            raise NotFoundError(f"the image of node {node} ({served.graph.frame_paths[node]}) cannot be "
                                f"read on this machine ({reason})") from None
        scale = size / max(image.shape[:2])
        if scale < 1:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        _, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        data = encoded.tobytes()
        with self._thumb_lock:
            self._thumbnails[key] = data
            while len(self._thumbnails) > THUMBNAIL_CACHE:
                self._thumbnails.popitem(last=False)
        return data


def decode_image(data: bytes, what: str) -> NDArray[np.uint8]:
    """An uploaded colour image as RGB uint8 (a clear error when it is not an image, or has
    more pixels than MAX_IMAGE_PIXELS by its header: refused before it is decoded)."""
    image = decode_image_bytes(data, cv2.IMREAD_COLOR, what)
    rgb: NDArray[np.uint8] = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    return rgb


def decode_depth(data: bytes, scale: float, what: str) -> NDArray[np.float32]:
    """An uploaded one-channel depth PNG -> metres, NaN where 0 (invalid)."""
    raw = decode_image_bytes(data, cv2.IMREAD_UNCHANGED, what)
    return depth_in_metres(raw, scale, (0,), what)
