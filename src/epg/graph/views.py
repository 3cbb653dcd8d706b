"""A node's pixels: from its sequence's source when that is on this machine, else from the
thumbnails stored in the map (`extra/thumbnails/*`, docs/format.md), so a map copied alone to a
server still shows what its nodes saw (docs/design.md section 24)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.data.views import FrameViews
from epg.errors import DatasetError, EpgError, MapFileError
from epg.graph.epg import EmbeddingPoseGraph
from epg.io.images import decode_image_bytes

THUMBNAIL_BYTES = "thumbnails/jpeg"
"""`extras` key of the nodes' JPEG thumbnails, concatenated (uint8 [B])."""
THUMBNAIL_END = "thumbnails/end"
"""`extras` key of the end offset of node n's JPEG in THUMBNAIL_BYTES (int64 [N])."""
THUMBNAIL_PX = 128
"""Default longest side of a stored thumbnail, pixels (the web app shows them at 96-160)."""
THUMBNAIL_QUALITY = 80
THUMBNAILS_BY_DEFAULT_UP_TO = 10_000
"""`epg build` stores thumbnails by default up to this many nodes (docs/design.md section 24)."""


def thumbnail_jpeg(image: NDArray[np.uint8], px: int, quality: int = THUMBNAIL_QUALITY) -> bytes:
    """An RGB image as JPEG bytes, its longest side at most `px`."""
    scale = px / max(image.shape[:2])
    if scale < 1:
        image = cast(NDArray[np.uint8], cv2.resize(image, None, fx=scale, fy=scale,
                                                   interpolation=cv2.INTER_AREA))
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise EpgError("JPEG encoding failed")
    return bytes(encoded.tobytes())


def has_thumbnails(graph: EmbeddingPoseGraph) -> bool:
    return THUMBNAIL_BYTES in graph.extras and THUMBNAIL_END in graph.extras


class NodeViews:
    """Colour (and depth) of a map's nodes, by node id.

    `image(node)` reads the node's frame from its source (`epg.data.views`: a folder's file,
    a bag's message, any reader's frame id; `data_root` when the data moved) and falls back to
    the map's stored thumbnail when the source is not here; `depth(node)` needs the source.
    A missing source is one DatasetError line naming it. Close it (or use `with`) to release
    open bags.
    """

    def __init__(self, graph: EmbeddingPoseGraph, data_root: str | Path | None = None) -> None:
        self.graph = graph
        self.frames = FrameViews(data_root)
        self._thumbs_checked = False

    def _description(self, node: int) -> dict[str, Any]:
        return self.graph.sequences[int(self.graph.sequence[node])]

    def source_image(self, node: int) -> NDArray[np.uint8]:
        """The node's full frame from its source (DatasetError when the source is absent)."""
        return self.frames.image(self._description(node), self.graph.frame_paths[node])

    def thumbnail(self, node: int) -> NDArray[np.uint8] | None:
        """The node's stored thumbnail (RGB), None when the map has none."""
        if not has_thumbnails(self.graph):
            return None
        data, ends = self.graph.extras[THUMBNAIL_BYTES], self.graph.extras[THUMBNAIL_END]
        if ends.shape != (len(self.graph),):
            return None  # made for another node set (nodes added since): `epg thumbnails` again
        if len(ends) and int(ends[-1]) != data.size:
            raise MapFileError(f"the map's thumbnail table ends at {int(ends[-1])} of {data.size} "
                               "bytes: it is damaged")
        if not self._thumbs_checked:
            self.graph.checked(f"extra/{THUMBNAIL_BYTES}", data)
            self._thumbs_checked = True
        start = int(ends[node - 1]) if node > 0 else 0
        bgr = decode_image_bytes(np.asarray(data[start:int(ends[node])]), cv2.IMREAD_COLOR,
                                 f"the stored thumbnail of node {node}")
        return cast(NDArray[np.uint8], cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))

    def image(self, node: int) -> NDArray[np.uint8]:
        """The node's frame from its source, else its stored thumbnail."""
        try:
            return self.source_image(node)
        except DatasetError:
            thumb = self.thumbnail(node)
            if thumb is None:
                raise
            return thumb

    def image_or_none(self, node: int) -> NDArray[np.uint8] | None:
        try:
            return self.image(node)
        except EpgError:
            return None

    def depth(self, node: int) -> NDArray[np.float32] | None:
        """The node's depth in metres from its source (None when the source has none)."""
        return self.frames.depth(self._description(node), self.graph.frame_paths[node])

    def locator(self, node: int) -> str:
        """Where the node's frame is: a file path, or `BAG#TOPIC@STAMP`."""
        return self.frames.locator(self._description(node), self.graph.frame_paths[node])

    def close(self) -> None:
        self.frames.close()

    def __enter__(self) -> NodeViews:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def default_thumbnails(nodes: int) -> int:
    """The thumbnail size `epg build` stores by default for a map of `nodes` nodes: THUMBNAIL_PX
    up to THUMBNAILS_BY_DEFAULT_UP_TO nodes, none above (docs/design.md section 24)."""
    return THUMBNAIL_PX if nodes <= THUMBNAILS_BY_DEFAULT_UP_TO else 0


def thumbnail_extras(graph: EmbeddingPoseGraph, px: int = THUMBNAIL_PX,
                     image_of: Callable[[int], NDArray[np.uint8]] | None = None,
                     progress: Callable[[int, int], None] | None = None,
                     ) -> dict[str, NDArray[Any]]:
    """The thumbnail extras of every node; `image_of(node)` gives its frame (default: read
    from its source, where a missing one is a DatasetError: thumbnails are made where the
    data is)."""
    if not 8 <= px <= 1024:
        raise EpgError(f"thumbnail size must be between 8 and 1024 pixels, got {px}")
    chunks: list[bytes] = []
    with NodeViews(graph) as views:
        read = image_of or views.source_image
        for node in range(len(graph)):
            chunks.append(thumbnail_jpeg(read(node), px))
            if progress is not None:
                progress(node + 1, len(graph))
    ends = np.cumsum([len(c) for c in chunks], dtype=np.int64)
    return {THUMBNAIL_BYTES: np.frombuffer(b"".join(chunks), np.uint8).copy(), THUMBNAIL_END: ends}


def attach_thumbnails(graph: EmbeddingPoseGraph, px: int = THUMBNAIL_PX,
                      image_of: Callable[[int], NDArray[np.uint8]] | None = None,
                      progress: Callable[[int, int], None] | None = None) -> int:
    """Store JPEG thumbnails of every node in `graph.extras`; returns their bytes."""
    extras = thumbnail_extras(graph, px, image_of, progress)
    graph.extras.update(extras)
    return int(extras[THUMBNAIL_BYTES].size + extras[THUMBNAIL_END].nbytes)
