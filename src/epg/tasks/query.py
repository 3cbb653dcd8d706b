"""Text and image queries against a map (paper Sec. IV-A and IV-D).

`MapSearch` loads the encoders a map was built with (exactly: same config, same fitted state)
and one index per modality on first use, so a robot querying in a loop pays for them once.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.encoders.base import Encoder, RelevanceRecipe, encoder_from_saved
from epg.errors import EncoderError, MapFileError
from epg.geometry.poses import yaw_pitch
from epg.graph.epg import PROFILE_KEY, STORED_INDEX_PREFIX, EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.graph.views import NodeViews
from epg.io.pages import release
from epg.tasks.extract import unreadable_message, unreadable_reason
from epg.tasks.index import (
    DEFAULT_NPROBE,
    INDEX_KINDS,
    CodeScanIndex,
    EmbeddingIndex,
    IndexKind,
    MapIndex,
    PQIndex,
    SearchIndex,
)
from epg.tasks.schema import Hit

TEXT_CACHE = 256
"""Text embeddings a `MapSearch` keeps (the oldest is dropped first)."""
NO_NODES = "the map has no nodes yet"
"""What a query on a map without nodes (a new live map's first seconds) answers: not found."""


@dataclass(frozen=True)
class QueryHit:
    """One ranked node: a pose that was really visited, its score and its image."""

    node: int
    score: float
    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float
    frame: str
    """The frame id as stored in the map (a dataset-relative path, or a bag's `TOPIC@STAMP`)."""
    image: str = ""
    """Where the frame is (`NodeViews.locator`): the dataset root (or `data_root`) / `frame`
    for file readers, `BAG#TOPIC@STAMP` for a bag; `MapSearch.views.image(node)` reads it."""
    relevance: float | None = None
    """Text queries: the encoder's relevance in [0, 1] (`RelevanceRecipe`); None otherwise."""

    def to_json(self) -> Hit:
        out = asdict(self) | {"position": list(self.position)}
        if self.relevance is None:
            del out["relevance"]
        return cast(Hit, out)


@dataclass(frozen=True)
class TextAnswer:
    """A text query's ranked hits and whether the map holds what it names: `found` when the
    best hit's relevance reaches the encoder's threshold."""

    query: str
    hits: list[QueryHit]
    found: bool
    best_relevance: float
    recipe: RelevanceRecipe
    reason: str | None = None
    """Why nothing was searched: the encoder cannot read the text (`MapSearch.unreadable`)."""

    def found_json(self) -> dict[str, Any]:
        """What `epg query --json` adds to a text query's answer (`tasks.answers.query_answer`);
        `reason` only when nothing was searched."""
        reason = {} if self.reason is None else {"reason": self.reason}
        return {"found": self.found, "best_relevance": round(self.best_relevance, 4),
                "threshold": self.recipe.threshold} | reason

    def to_json(self) -> dict[str, Any]:
        return {"query": self.query, **self.found_json(), "results": [h.to_json() for h in self.hits]}

    def not_found_message(self) -> str:
        if self.reason is not None:
            return unreadable_message(self.query, self.reason)
        return (f'I did not find "{self.query}" in this map (best relevance '
                f"{self.best_relevance:.2f}, below the encoder's threshold {self.recipe.threshold:.2f})")


def profile_index_kind(graph: EmbeddingPoseGraph) -> IndexKind:
    """The index kind the map's stored re-localization profile names, else `auto`."""
    stored = graph.build.get(PROFILE_KEY)
    kind = stored.get("index_kind", "auto") if isinstance(stored, dict) else "auto"
    return next((k for k in INDEX_KINDS if k == kind), "auto")


class MapSearch:
    """Queries over one map; encoders and indexes are built lazily and cached."""

    def __init__(self, graph: EmbeddingPoseGraph, device: str | None = None,
                 index_kind: IndexKind | None = None, nprobe: int = DEFAULT_NPROBE,
                 encoders: Mapping[str, Encoder] | None = None,
                 data_root: str | Path | None = None) -> None:
        """`encoders`: the map's encoders when already in memory (e.g. right after a build);
        `data_root`: where the map's dataset lies now, if it moved (for the hits' `image`);
        `index_kind`: default the one the map's re-localization profile names (`auto`)."""
        self.graph = graph
        self.data_root = data_root
        self.views = NodeViews(graph, data_root)
        """The nodes' pixels (`epg.graph.views`): from their source, else the stored thumbnails."""
        self.device = device
        self.index_kind: IndexKind = index_kind or profile_index_kind(graph)
        self.nprobe = nprobe
        self._encoders: dict[str, Encoder] = dict(encoders or {})
        self._indexes: dict[str, MapIndex] = {}
        self._texts: dict[str, NDArray[np.float32]] = {}
        self._canonical: NDArray[np.float32] | None = None

    def encoder(self, modality: str) -> Encoder:
        """The map's own encoder for `modality` (a clear error when missing or not installed)."""
        if modality not in self._encoders:
            if modality not in self.graph.modalities:
                self.graph.embedding(modality)
            runtime = {"device": self.device} if self.device else {}
            self._encoders[modality] = encoder_from_saved(
                self.graph.encoders[modality], self.graph.encoder_state.get(modality, {}), **runtime)
        return self._encoders[modality]

    def index(self, modality: str) -> MapIndex:
        """The search index of `modality`: stored in the map when `epg index` put one there;
        asymmetric distance on the codes for `pq`, and for `auto` on a map that keeps only
        codes (re-ranked with fp16 when the map keeps both). Its answers are checked
        (`MapIndex`): a score no intact map gives is an error, not a hit."""
        if modality not in self._indexes:
            self._indexes[modality] = MapIndex(self._make_index(modality),
                                              getattr(self.graph.source, "path", None))
        return self._indexes[modality]

    def _make_index(self, modality: str) -> SearchIndex:
        stored = self.graph.extras.get(STORED_INDEX_PREFIX + modality)
        codes_only = modality in self.graph.codes and modality not in self.graph.embeddings
        if self.index_kind == "pq" or (self.index_kind == "auto" and codes_only and stored is None):
            if modality not in self.graph.codes:
                self.graph.embedding(modality)
                raise MapFileError(f"map has no {modality} codes for a pq search; make them "
                                   "with 'epg compress' or build with --codec")
            return PQIndex(self.graph.codecs[modality], self.graph.stored_codes(modality),
                           self.graph.embedding(modality) if modality in self.graph.embeddings else None)
        if stored is not None and self.index_kind == "auto":
            self.graph.checked(f"extra/{STORED_INDEX_PREFIX}{modality}", stored)
            index: SearchIndex = CodeScanIndex.from_bytes(
                stored, self.graph.codecs[modality], self.graph.stored_codes(modality)) if codes_only \
                else EmbeddingIndex.from_bytes(stored, self.nprobe, self.graph.embedding(modality))
            release(stored)
            return index
        return EmbeddingIndex(self.graph.embedding(modality), self.index_kind, self.nprobe)

    def yaw_pitch_deg(self, nodes: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Yaw and pitch (degrees, about the map's up) of the viewing direction of `nodes`,
        computed for those nodes only (a 10 M-node map is not turned into angles to answer)."""
        rows = np.asarray(nodes, dtype=np.int64).reshape(-1)
        yaw, pitch = yaw_pitch(np.asarray(self.graph.rotations[rows][:, :, 2], dtype=np.float64),
                               self.graph.grid.up)
        return np.degrees(yaw), np.degrees(pitch)

    @cached_property
    def node_yaw_deg(self) -> NDArray[np.float64]:
        """[N] every node's yaw (degrees), made on first use (a start given with a heading)."""
        return np.degrees(yaw_pitch(self.graph.directions, self.graph.grid.up)[0]) if len(
            self.graph) else np.zeros(0)

    def hit(self, node: int, score: float, relevance: float | None = None) -> QueryHit:
        """Node `node` as a result; `score` is clipped to [-1, 1] (fp16 embeddings of a node's
        own image give 1.0001)."""
        return self.hits([node], [score], None if relevance is None else [relevance])[0]

    def hits(self, nodes: Sequence[int], scores: Sequence[float],
             relevance: Sequence[float] | None = None) -> list[QueryHit]:
        """`hit` for each of `nodes` (negative ids, FAISS's "no hit", skipped); their angles
        computed in one pass (a route's thousands of waypoints, a query's k hits)."""
        kept = [i for i, n in enumerate(nodes) if n >= 0]
        rows = np.asarray([nodes[i] for i in kept], dtype=np.int64)
        yaw, pitch = self.yaw_pitch_deg(rows)
        positions = np.asarray(self.graph.positions[rows], dtype=np.float64)
        return [QueryHit(int(rows[j]), float(np.clip(scores[i], -1.0, 1.0)),
                         (float(positions[j, 0]), float(positions[j, 1]), float(positions[j, 2])),
                         float(yaw[j]), float(pitch[j]), self.graph.frame_paths[int(rows[j])],
                         self.views.locator(int(rows[j])), None if relevance is None else float(relevance[i]))
                for j, i in enumerate(kept)]

    def search(self, modality: str, embeddings: NDArray[np.float32], k: int) -> list[list[QueryHit]]:
        """Ranked hits for each row of `embeddings` in the `modality` space."""
        result = self.index(modality).search(embeddings, k)
        return [self.hits(ids, scores) for ids, scores in zip(result.ids.tolist(), result.scores.tolist())]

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
        """Nodes whose images best match `text` (semantic embeddings), with their relevance."""
        hits = self.search("semantic", self.text_embedding(text), k)[0]
        relevance = self.relevance([h.node for h in hits], [h.score for h in hits])
        return [replace(h, relevance=float(r)) for h, r in zip(hits, relevance)]

    @property
    def relevance_recipe(self) -> RelevanceRecipe:
        """The map's semantic encoder's relevance recipe (its canonical phrases, threshold)."""
        return self.encoder("semantic").relevance_recipe

    def relevance(self, nodes: Sequence[int], scores: Sequence[float]) -> NDArray[np.float32]:
        """Relevance [len(nodes)] of nodes whose cosines with a text query are `scores`."""
        recipe = self.relevance_recipe
        if self._canonical is None:
            self._canonical = self.encoder("semantic").canonical_embeddings()
        node_ids = np.asarray(nodes, dtype=np.int64)
        emb = self.graph.embedding_rows("semantic", node_ids)
        return recipe.relevance(np.clip(np.asarray(scores, np.float64), -1, 1), emb @ self._canonical.T)

    def unreadable(self, text: str) -> str | None:
        """Why the map's semantic encoder cannot read `text` (one line: not English), or None."""
        english_only = self.encoder("semantic").reads_english_only
        return unreadable_reason(text) if english_only else None

    def answer(self, text: str, k: int = 5) -> TextAnswer:
        """`text`'s top-k hits and whether the map holds it at all (`found`); a text the
        encoder cannot read is not found, with the reason, and not searched."""
        reason = self.unreadable(text)
        if reason is not None:
            return TextAnswer(text, [], False, 0.0, self.relevance_recipe, reason)
        hits = self.text(text, k)
        best = max((h.relevance or 0.0 for h in hits), default=0.0)
        recipe = self.relevance_recipe
        return TextAnswer(text, hits, bool(hits) and best >= recipe.threshold, best, recipe)

    def text_scores(self, text: str) -> NDArray[np.float32]:
        """Cosine similarity of every node with `text` ([N], exact)."""
        return self.graph.embedding("semantic").astype(np.float32) @ self.text_embedding(text)[0]

    def images(self, images: list[NDArray[np.uint8]], k: int = 5,
               modality: str = "localization") -> list[list[QueryHit]]:
        """Nodes that look most like each image (localization embeddings by default)."""
        return self.search(modality, self.encoder(modality).encode(images), k)

    def image(self, image: NDArray[np.uint8], k: int = 5, modality: str = "localization") -> list[QueryHit]:
        return self.images([image], k, modality)[0]

    def close(self) -> None:
        """Release the files the node views hold open (bags)."""
        self.views.close()



@dataclass(frozen=True)
class MapHit:
    """A hit of a search over several maps: which map, and the node in it."""

    map: str
    hit: QueryHit

    @property
    def score(self) -> float:
        return self.hit.score

    def to_json(self) -> dict[str, Any]:
        return {"map": self.map} | self.hit.to_json()


def _encoder_key(graph: EmbeddingPoseGraph, modality: str) -> str:
    """Identity of a map's encoder for `modality`: description and fitted state."""
    digest = hashlib.sha256(json.dumps(graph.encoders[modality], sort_keys=True).encode())
    for name, array in sorted(graph.encoder_state.get(modality, {}).items()):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


class MultiMapSearch:
    """Queries over several maps (one per building or drive) merged into one ranking.

    Each map answers with its own index; hits are merged by score (ties: map order, then
    rank), each naming its map. Maps must use the same encoder (name, config, dimension) for
    the queried modality, so their scores are cosines in one space; a query is encoded once
    per distinct fitted encoder state.
    """

    def __init__(self, searches: Mapping[str, MapSearch]) -> None:
        if not searches:
            raise MapFileError("no maps to search")
        self.searches = dict(searches)

    @classmethod
    def open(cls, paths: Sequence[str | Path], **options: Any) -> MultiMapSearch:
        """Memory-map each map file; names are the file stems (the path where stems repeat)."""
        stems = [Path(p).stem for p in paths]
        names = [Path(p).stem if stems.count(Path(p).stem) == 1 else str(p) for p in paths]
        if len(set(names)) != len(names):
            raise MapFileError("the same map is given twice")
        return cls({name: MapSearch(load_map(p), **options) for name, p in zip(names, paths)})

    def _check_encoders(self, modality: str) -> None:
        described = {}
        for name, search in self.searches.items():
            if modality not in search.graph.modalities:
                raise MapFileError(f"map '{name}' has no {modality} embeddings")
            d = search.graph.encoders.get(modality, {})
            described[name] = (d.get("name"), json.dumps(d.get("config"), sort_keys=True), d.get("dim"))
        if len(set(described.values())) > 1:
            listing = ", ".join(f"{n}: {v[0]} {v[2]}-d" for n, v in described.items())
            raise MapFileError(f"the maps use different {modality} encoders ({listing}); their "
                               "scores cannot be merged")

    def _merged(self, modality: str, embed: Callable[[MapSearch], NDArray[np.float32]],
                k: int) -> list[list[MapHit]]:
        self._check_encoders(modality)
        cache: dict[str, NDArray[np.float32]] = {}
        merged: list[list[tuple[float, int, int, MapHit]]] = []
        for order, (name, search) in enumerate(self.searches.items()):
            key = _encoder_key(search.graph, modality)
            if key not in cache:
                cache[key] = embed(search)
            for q, hits in enumerate(search.search(modality, cache[key], k)):
                while len(merged) <= q:
                    merged.append([])
                merged[q] += [(-h.score, order, rank, MapHit(name, h)) for rank, h in enumerate(hits)]
        return [[entry[3] for entry in sorted(rows, key=lambda e: e[:3])[:k]] for rows in merged]

    def unreadable(self, text: str) -> str | None:
        """Why the maps' semantic encoder cannot read `text` (`MapSearch.unreadable`), or None."""
        self._check_encoders("semantic")
        return next(iter(self.searches.values())).unreadable(text)

    def text(self, text: str, k: int = 5) -> list[MapHit]:
        """The k best nodes over all maps for `text` (semantic embeddings)."""
        return self._merged("semantic", lambda s: s.text_embedding(text), k)[0]

    def images(self, images: list[NDArray[np.uint8]], k: int = 5,
               modality: str = "localization") -> list[list[MapHit]]:
        """The k best nodes over all maps for each image."""
        return self._merged(modality, lambda s: s.encoder(modality).encode(images), k)

    def image(self, image: NDArray[np.uint8], k: int = 5, modality: str = "localization") -> list[MapHit]:
        return self.images([image], k, modality)[0]

    def embeddings(self, modality: str, embeddings: NDArray[np.float32], k: int) -> list[list[MapHit]]:
        """Merged hits for query rows already in the maps' (shared) embedding space."""
        return self._merged(modality, lambda _s: np.asarray(embeddings, np.float32), k)
