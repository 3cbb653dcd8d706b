"""The maps a server answers from, each loaded once with its encoders and indexes warm.

A request only encodes its query and searches: `MapSearch` keeps the encoders, the FAISS
indexes and (for ICP) the preprocessed scene cloud; each map has a lock because the encoders
and lazily built caches are shared by the server's worker threads.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.data.frame import depth_in_metres
from epg.errors import EpgError
from epg.graph.scene import SCENE_POINTS_KEY
from epg.graph.storage import load_map
from epg.tasks.locate import scene_refiner
from epg.tasks.query import MapSearch

THUMBNAIL_SIZES = (16, 1024)
"""Smallest and largest thumbnail side (pixels) a request may ask for."""
THUMBNAIL_CACHE = 1024
JPEG_QUALITY = 85


class NotFoundError(EpgError):
    """An unknown map, node or image (HTTP 404)."""


@dataclass
class ServedMap:
    name: str
    path: Path
    search: MapSearch
    lock: threading.Lock = field(default_factory=threading.Lock)
    _refiner: Any = None

    @property
    def graph(self) -> Any:
        return self.search.graph

    @property
    def scene_cloud(self) -> bool:
        """Whether the map stores a scene cloud (ICP is possible)."""
        return SCENE_POINTS_KEY in self.graph.extras

    def refiner(self) -> Any:
        """The ICP refiner on the map's scene cloud, preprocessed on first use."""
        if self._refiner is None:
            self._refiner = scene_refiner(self.graph)
        return self._refiner

    def check_node(self, node: int) -> int:
        if not 0 <= node < len(self.graph):
            raise NotFoundError(f"map '{self.name}' has no node {node} (nodes 0..{len(self.graph) - 1})")
        return node

    def entry(self) -> dict[str, Any]:
        return {"name": self.name, "nodes": len(self.graph), "file": str(self.path),
                "encoders": {m: d["name"] for m, d in self.graph.encoders.items()},
                "scene_cloud": self.scene_cloud}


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
    """Named maps, loaded once (`warm`: encoders, indexes and one dummy query each, so the first
    request is as fast as the next)."""

    def __init__(self, maps: Mapping[str, str | Path], device: str | None = None, warm: bool = True) -> None:
        if not maps:
            raise EpgError("no map to serve")
        self.maps: dict[str, ServedMap] = {}
        for name, path in maps.items():
            self.maps[name] = ServedMap(name, Path(path), MapSearch(load_map(path), device=device))
        self._thumbnails: OrderedDict[tuple[str, int, int], bytes] = OrderedDict()
        self._thumb_lock = threading.Lock()
        if warm:
            for served in self.maps.values():
                self.warm(served)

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

    def get(self, name: str | None) -> ServedMap:
        """The map called `name` (None: the first one served)."""
        if name is None:
            return next(iter(self.maps.values()))
        if name not in self.maps:
            raise NotFoundError(f"no map named '{name}' (serving: {', '.join(self.maps)})")
        return self.maps[name]

    @contextmanager
    def use(self, name: str | None) -> Iterator[ServedMap]:
        """The map, locked for one request's computation."""
        served = self.get(name)
        with served.lock:
            yield served

    def thumbnail(self, name: str, node: int, size: int) -> bytes:
        """A JPEG of node `node`'s frame, longest side `size` (cached). The file is the one the
        map stores for that node; nothing of the request but the node id picks it."""
        served = self.get(name)
        served.check_node(node)
        lo, hi = THUMBNAIL_SIZES
        if not lo <= size <= hi:
            raise EpgError(f"size must be between {lo} and {hi} pixels, got {size}")
        key = (name, node, size)
        with self._thumb_lock:
            if key in self._thumbnails:
                self._thumbnails.move_to_end(key)
                return self._thumbnails[key]
        image = cv2.imread(str(served.search.image_path(node)), cv2.IMREAD_COLOR)
        if image is None:
            raise NotFoundError(f"the image of node {node} ({served.graph.frame_paths[node]}) is not on this "
                           "machine")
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


MAX_PIXELS = 40_000_000


def decode_image(data: bytes, what: str) -> NDArray[np.uint8]:
    """An uploaded colour image as RGB uint8 (a clear error when it is not an image)."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if image is None:
        raise EpgError(f"{what}: cannot decode the image (send a JPEG or PNG)")
    if image.shape[0] * image.shape[1] > MAX_PIXELS:
        raise EpgError(f"{what}: {image.shape[1]}x{image.shape[0]} pixels is more than {MAX_PIXELS}")
    rgb: NDArray[np.uint8] = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    return rgb


def decode_depth(data: bytes, scale: float, what: str) -> NDArray[np.float32]:
    """An uploaded one-channel depth PNG -> metres, NaN where 0 (invalid)."""
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if raw is None:
        raise EpgError(f"{what}: cannot decode the depth image (send a 16-bit PNG)")
    if raw.shape[0] * raw.shape[1] > MAX_PIXELS:
        raise EpgError(f"{what}: {raw.shape[1]}x{raw.shape[0]} pixels is more than {MAX_PIXELS}")
    return depth_in_metres(raw, scale, (0,), what)
