"""Text and image queries against a map (paper Sec. IV-A and IV-D).

`MapSearch` loads the encoders a map was built with (exactly: same config, same fitted state)
and one index per modality on first use, so a robot querying in a loop pays for them once.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.encoders.base import Encoder, encoder_from_saved
from epg.errors import EncoderError
from epg.geometry.poses import pose_yaw_pitch
from epg.graph.epg import STORED_INDEX_PREFIX, EmbeddingPoseGraph
from epg.tasks.index import DEFAULT_NPROBE, EmbeddingIndex, IndexKind

TEXT_CACHE = 256
"""Text embeddings a `MapSearch` keeps (the oldest is dropped first)."""


@dataclass(frozen=True)
class QueryHit:
    """One ranked node: a pose that was really visited, its score and its image."""

    node: int
    score: float
    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    frame: str
    """Dataset-relative image path."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self) | {"position": list(self.position)}


class MapSearch:
    """Queries over one map; encoders and indexes are built lazily and cached."""

    def __init__(self, graph: EmbeddingPoseGraph, device: str | None = None,
                 index_kind: IndexKind = "auto", nprobe: int = DEFAULT_NPROBE,
                 encoders: Mapping[str, Encoder] | None = None) -> None:
        """`encoders`: the map's encoders when already in memory (e.g. right after a build)."""
        self.graph = graph
        self.device = device
        self.index_kind = index_kind
        self.nprobe = nprobe
        self._encoders: dict[str, Encoder] = dict(encoders or {})
        self._indexes: dict[str, EmbeddingIndex] = {}
        self._texts: dict[str, NDArray[np.float32]] = {}
        yaw, pitch = pose_yaw_pitch(graph.poses, graph.grid.up) if len(graph) else ([], [])
        self._yaw_deg = np.degrees(np.asarray(yaw))
        self._pitch_deg = np.degrees(np.asarray(pitch))

    def encoder(self, modality: str) -> Encoder:
        """The map's own encoder for `modality` (a clear error when missing or not installed)."""
        if modality not in self._encoders:
            self.graph.embedding(modality)
            runtime = {"device": self.device} if self.device else {}
            self._encoders[modality] = encoder_from_saved(
                self.graph.encoders[modality], self.graph.encoder_state.get(modality, {}), **runtime)
        return self._encoders[modality]

    def index(self, modality: str) -> EmbeddingIndex:
        """The search index of `modality`: stored in the map when `epg index` put one there."""
        if modality not in self._indexes:
            stored = self.graph.extras.get(STORED_INDEX_PREFIX + modality)
            if stored is not None and self.index_kind == "auto":
                if self.graph.source is not None:
                    self.graph.source.check(f"extra/{STORED_INDEX_PREFIX}{modality}", stored)
                self._indexes[modality] = EmbeddingIndex.from_bytes(stored, self.nprobe)
            else:
                self._indexes[modality] = EmbeddingIndex(self.graph.embedding(modality),
                                                         self.index_kind, self.nprobe)
        return self._indexes[modality]

    def hit(self, node: int, score: float) -> QueryHit:
        p = self.graph.positions[node]
        return QueryHit(int(node), float(score), (float(p[0]), float(p[1]), float(p[2])),
                        float(self._yaw_deg[node]), float(self._pitch_deg[node]),
                        self.graph.frame_paths[node])

    def search(self, modality: str, embeddings: NDArray[np.float32], k: int) -> list[list[QueryHit]]:
        """Ranked hits for each row of `embeddings` in the `modality` space."""
        result = self.index(modality).search(embeddings, k)
        return [[self.hit(n, s) for n, s in zip(ids, scores) if n >= 0]
                for ids, scores in zip(result.ids.tolist(), result.scores.tolist())]

    def text_embedding(self, text: str) -> NDArray[np.float32]:
        """`text` in the map's semantic space [1, d] (a clear error without a text tower).
        The last TEXT_CACHE texts are kept: `ask` scores a text twice, a client often repeats it."""
        cached = self._texts.get(text)
        if cached is not None:
            return cached.copy()
        encoder = self.encoder("semantic")
        if not encoder.supports_text:
            raise EncoderError(f"the map's semantic encoder '{encoder.name}' cannot embed text")
        embedding = encoder.encode_text([text])
        self._texts[text] = embedding
        while len(self._texts) > TEXT_CACHE:
            self._texts.pop(next(iter(self._texts)))
        return embedding.copy()

    def text(self, text: str, k: int = 5) -> list[QueryHit]:
        """Nodes whose images best match `text` (semantic embeddings)."""
        return self.search("semantic", self.text_embedding(text), k)[0]

    def text_scores(self, text: str) -> NDArray[np.float32]:
        """Cosine similarity of every node with `text` ([N], exact)."""
        return self.graph.embedding("semantic").astype(np.float32) @ self.text_embedding(text)[0]

    def images(self, images: list[NDArray[np.uint8]], k: int = 5,
               modality: str = "localization") -> list[list[QueryHit]]:
        """Nodes that look most like each image (localization embeddings by default)."""
        return self.search(modality, self.encoder(modality).encode(images), k)

    def image(self, image: NDArray[np.uint8], k: int = 5, modality: str = "localization") -> list[QueryHit]:
        return self.images([image], k, modality)[0]

    def image_path(self, node: int, data_root: str | Path | None = None) -> Path:
        return self.graph.image_path(node, data_root)

