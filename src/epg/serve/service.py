"""The maps a server answers from, each loaded once with its encoders and indexes warm.

A request only encodes its query and searches: `MapSearch` keeps the encoders, the FAISS
indexes and (for ICP) the preprocessed scene cloud. Each map computes on its own one-thread
executor (`MapService.call`): the encoders and caches are not shared between threads, requests
to one map take turns without holding a server thread while they wait, and a slow map (ICP)
never starves the other maps or the endpoints that only read.

A served map is never memory-mapped from the file it was given: a file copied over it (same
inode; smaller: SIGBUS, larger: wrong offsets) must not reach the server. It is read into
memory, or (`map_memory`: a file over `read_whole_max_mb` by default) copied to a private
file of the server's, memory-mapped from there and unlinked (`epg.io.privatecopy`): no path
reaches the mapped inode, and only the pages in use are resident. The file's identity
(device, inode, size, mtime, ctime) is kept from load time: `/api/maps` says when the file
changed (`stale`), the server keeps answering from what it loaded, and `reload` (POST
/api/maps/NAME/reload, SIGHUP) swaps in the new file, whole or not at all.
"""

from __future__ import annotations

import asyncio
import tempfile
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
from epg.errors import EncoderError, EpgError, MapFileError
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import SCENE_POINTS_KEY
from epg.graph.storage import load_map
from epg.graph.views import thumbnail_jpeg
from epg.io.filestamp import FileStamp
from epg.io.images import decode_image_bytes
from epg.io.privatecopy import PrivateCopies
from epg.serve.settings import ServeSettings
from epg.tasks.answers import floor_plan_answer
from epg.tasks.floorplan import floor_plan
from epg.tasks.live import LiveMap, create_live_map
from epg.tasks.locate import scene_refiner
from epg.tasks.navigate import position_tree, route_graph
from epg.tasks.query import MapSearch
from epg.tasks.schema import FloorPlanAnswer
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


def read_map_copied(path: Path, copies: PrivateCopies) -> tuple[EmbeddingPoseGraph, FileStamp]:
    """The map at `path` memory-mapped from a private copy in `copies` (unlinked once mapped),
    and the stamp of the file it was copied from; a file that changed while it was copied is
    refused. The graph's source keeps `path` for its messages: nothing reads the file by path
    once it is loaded (the tensors checked later are mapped already)."""
    with copies.copy(path) as (copy, stamp):
        graph = load_map(copy, mmap=True)
    if graph.source is not None:
        graph.source.path = path
    return graph, stamp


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
    live: LiveMap | None = None
    """Set for a live map: `search` is then its latest snapshot, taken per request."""
    _refiner: Any = None
    _floor_plan: FloorPlanAnswer | None = None
    _plan_lock: threading.Lock = field(default_factory=threading.Lock)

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

    def floor_plan(self) -> FloorPlanAnswer:
        """The floor plan answer of the map, computed once (`epg.tasks.floorplan`)."""
        with self._plan_lock:
            if self._floor_plan is None:
                self._floor_plan = floor_plan_answer(floor_plan(self.graph))
            return self._floor_plan

    def check_node(self, node: int) -> int:
        if not 0 <= node < len(self.graph):
            raise NotFoundError(f"map '{self.name}' has no node {node} (nodes 0..{len(self.graph) - 1})")
        return node

    def changes(self) -> list[str]:
        """How the file on disk differs from the one loaded (a live map: from the one it last
        read or wrote itself; empty: the same)."""
        if self.live is not None:
            self.stamp, self.loaded_at = self.live.file_stamp, self.live.file_at
        return self.stamp.changes(FileStamp.of(self.path))

    def entry(self) -> dict[str, Any]:
        if self.live is not None:
            self.search = self.live.search()
        changed = self.changes()
        loaded = datetime.fromtimestamp(self.loaded_at, timezone.utc).isoformat(timespec="seconds")
        return {"name": self.name, "nodes": len(self.graph), "file": str(self.path),
                "encoders": {m: d["name"] for m, d in self.graph.encoders.items()},
                "scene_cloud": self.scene_cloud, "file_bytes": self.stamp.size, "loaded_at": loaded,
                "stale": bool(changed), "changed": changed}


def warm_image_shape(graph: EmbeddingPoseGraph) -> tuple[int, int, int]:
    """The warm-up image's shape: the first node's camera, else 240 x 320 (the format lets a
    sequence store no intrinsics, as the synthetic city maps of bench_storage do)."""
    if not len(graph) or "intrinsics" not in graph.sequences[int(graph.sequence[0])]:
        return (240, 320, 3)
    intr = graph.intrinsics(0)
    return (intr.height, intr.width, 3)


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

    def __init__(self, maps: Mapping[str, str | Path], device: str | None = None, warm: bool = True,
                 live_dir: str | Path | None = None, map_memory: str = ServeSettings.map_memory,
                 read_whole_max_mb: float = ServeSettings.read_whole_max_mb,
                 copy_dir: str | Path | None = None, **live_options: Any) -> None:
        """`map_memory`, `read_whole_max_mb`, `copy_dir`: how a map file is held (ServeSettings')."""
        if not maps and live_dir is None:
            raise EpgError("no map to serve")
        self.device = device
        self.warm_maps = warm
        self.map_memory = map_memory
        self.read_whole_max_bytes = read_whole_max_mb * 1e6
        self.copy_dir = copy_dir
        self._copies: PrivateCopies | None = None
        self.live_dir = Path(live_dir) if live_dir is not None else None
        self.live_options = live_options
        self.maps: dict[str, ServedMap] = {}
        for name, path in maps.items():
            self.maps[name] = self.load(name, Path(path))
        if self.live_dir is not None:
            if not self.live_dir.is_dir():
                raise EpgError("the live maps folder does not exist", self.live_dir)
            for path in sorted(self.live_dir.glob("*.epg")):
                self._add_live(LiveMap(path, device=device, **live_options))
        self._thumbnails: OrderedDict[tuple[str, float, int, int], bytes] = OrderedDict()
        self._thumb_lock = threading.Lock()
        self._reload_lock = threading.Lock()

    def copied(self, path: Path) -> bool:
        """Whether the map at `path` is served from a private copy (else read whole)."""
        if self.map_memory != "auto":
            return self.map_memory == "private-copy"
        stamp = FileStamp.of(path)
        return stamp is not None and stamp.size > self.read_whole_max_bytes

    def load(self, name: str, path: Path) -> ServedMap:
        """Map `name` from `path`, read whole or memory-mapped from a private copy (`copied`),
        warm unless the service was made with warm=False."""
        if self.copied(path):
            if self._copies is None:
                self._copies = PrivateCopies(self.copy_dir)
            graph, stamp = read_map_copied(path, self._copies)
        else:
            graph, stamp = read_map_whole(path)
        served = ServedMap(name, path, MapSearch(graph, device=self.device), stamp)
        if self.warm_maps:
            self.warm(served)
        return served

    @staticmethod
    def warm(served: ServedMap) -> None:
        """Every modality's index and encoder, codes-only ones included (a 10 M-node map keeps
        only codes: its first query would read the stored index). A codes-only modality whose
        encoder cannot run here stays unwarmed, as before, and its queries get the encoder's 400."""
        search = served.search
        for modality in served.graph.modalities:
            search.index(modality)
            try:
                encoder = search.encoder(modality)
            except EncoderError:
                if modality in served.graph.embeddings:
                    raise
                continue
            if modality == "semantic" and encoder.supports_text:
                search.text("warm up", 1)
            if modality == "localization":
                search.image(np.zeros(warm_image_shape(served.graph), np.uint8), 1)
        map_thresholds(served.graph)
        route_graph(served.graph)  # reads the stored route graph or contracts the edges: routes are warm
        position_tree(served.graph)  # a large map's nearest start node: navigation is warm
        if SCENE_POINTS_KEY in served.graph.extras:
            served.refiner()

    def _add_live(self, live: LiveMap) -> ServedMap:
        if live.name in self.maps:
            live.close(compact=False)
            raise EpgError(f"a map named '{live.name}' is served already")
        served = ServedMap(live.name, live.path, live.search(), live.file_stamp, live.file_at, live=live)
        self.maps[live.name] = served
        return served

    def create_live(self, name: str, vocab_bytes: bytes | None = None, **settings: Any) -> ServedMap:
        """A new live map `name` in the live folder (`settings`: `create_live_map`'s;
        `vocab_bytes`: an uploaded `epg fit-vocab` file, kept in the map's encoder state)."""
        if self.live_dir is None:
            raise EpgError("this server has no --live-dir: it cannot create live maps")
        if name in self.maps:
            raise EpgError(f"a map named '{name}' exists already")
        with self._reload_lock, tempfile.TemporaryDirectory(dir=self.live_dir) as scratch:
            if vocab_bytes is not None:
                settings["vocab"] = Path(scratch) / "vocab.safetensors"
                settings["vocab"].write_bytes(vocab_bytes)
            live = create_live_map(self.live_dir, name, device=self.device, **settings, **self.live_options)
            return self._add_live(live)

    def live(self, name: str) -> LiveMap:
        """The live map `name` (an error for a map served from a file)."""
        served = self.get(name)
        if served.live is None:
            raise EpgError(f"map '{name}' is not a live map (serve it with --live-dir to add frames)")
        return served.live

    def close(self) -> None:
        """Fold every live map's journal into its file (a clean shutdown) and remove the
        private copies' folder (the copies are unlinked already); a live map that cannot
        be (its file changed under it) keeps its journal, the others are still folded, and
        the first such error is raised at the end."""
        errors: list[EpgError] = []
        for served in self.maps.values():
            if served.live is not None:
                try:
                    served.live.close(compact=True)
                except EpgError as exc:
                    errors.append(exc)
        if self._copies is not None:
            self._copies.close()
        if errors:
            raise errors[0]

    def get(self, name: str | None) -> ServedMap:
        """The map called `name` (None: the first one served); a live map with its latest
        snapshot as `search`."""
        if name is None:
            if not self.maps:
                raise NotFoundError("no map is served yet")
            served = next(iter(self.maps.values()))
        elif name not in self.maps:
            raise NotFoundError(f"no map named '{name}' (serving: {', '.join(self.maps) or 'none'})")
        else:
            served = self.maps[name]
        if served.live is not None:
            served.stamp, served.loaded_at = served.live.file_stamp, served.live.file_at
            if not served.lock.locked():
                served.search = served.live.search()
        return served

    @contextmanager
    def use(self, name: str | None) -> Iterator[ServedMap]:
        """The map, locked for one computation (uncontended on the map's executor, where
        `call` runs work; a caller on another thread waits its turn)."""
        served = self.get(name)
        with served.lock:
            if served.live is not None:
                served.search = served.live.search()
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
            if old.live is not None:
                raise EpgError(f"map '{name}' is live: it grows from its journal and needs no reload")
            new = self.load(name, old.path)
            self.maps[name] = new
            old.executor.submit(old.search.close)  # after the requests already queued on it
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
        search = served.search
        key = (name, served.loaded_at + (served.live.version if served.live else 0), node, size)
        with self._thumb_lock:
            if key in self._thumbnails:
                self._thumbnails.move_to_end(key)
                return self._thumbnails[key]
        try:
            if served.live is not None:
                image = served.live.node_image(search, node)
            else:
                image = search.views.image(node)
        except EpgError as exc:
            raise NotFoundError(f"the image of node {node} ({served.graph.frame_paths[node]}) cannot be "
                                f"read on this machine ({exc}) and the map stores no thumbnails "
                                "('epg thumbnails MAP' where the data is)") from None
        data = thumbnail_jpeg(image, size, JPEG_QUALITY)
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
