"""Nearest-embedding search over map nodes with FAISS (paper Sec. IV-A: a vector database).

- `exact`: `IndexFlatIP` over float32 copies, the same ranking as a numpy brute force;
- `ivf`: an inverted file with fp16 storage (`IVF{nlist},SQfp16`), nlist ~ 4 sqrt(N), probing
  `nprobe` lists per query: what keeps million-node maps interactive (an exact scan is bound
  by memory bandwidth). Chosen over HNSW (slow to build at 1 M on 2 cores) and IVF-PQ (slow to
  train, lower recall) by measurement, see benchmarks/bench_query.py.
- `pq`: asymmetric distance on a map's product-quantised codes (`epg.graph.codec`), the
  query exact and the nodes decoded through per-query lookup tables (FAISS `IndexPQ`); with
  fp16 vectors at hand, a short list of `rerank` candidates is re-scored exactly.
- `auto`: exact below `AUTO_EXACT_MAX` nodes, ivf above.

A built index serialises to a uint8 array, so `epg index` can store it in the map and loading
is instant.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import faiss
import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.errors import EpgError, MapFileError
from epg.graph.codec import PQCodec
from epg.graph.epg import STORED_INDEX_PREFIX, EmbeddingPoseGraph

IndexKind = Literal["auto", "exact", "ivf", "pq"]
INDEX_KINDS: tuple[IndexKind, ...] = ("auto", "exact", "ivf", "pq")
DEFAULT_RERANK = 100
"""Candidates a `pq` search re-scores with fp16 vectors when the map keeps them."""
AUTO_EXACT_MAX = 50_000
DEFAULT_NPROBE = 16


def ivf_lists(n: int) -> int:
    """Number of inverted lists for n vectors: about 4 sqrt(n), with >= 39 training points each."""
    return int(max(16, min(65536, round(4 * math.sqrt(n)), n // 39)))


@dataclass
class SearchResult:
    """Best-first scores (cosine) and node ids for each query; id -1 where fewer than k exist."""

    scores: NDArray[np.float32]
    ids: NDArray[np.int64]


class EmbeddingIndex:
    """Inner-product search over L2-normalised rows (cosine similarity)."""

    def __init__(self, vectors: ArrayLike, kind: IndexKind = "auto", nprobe: int = DEFAULT_NPROBE,
                 seed: int = 0) -> None:
        x = np.ascontiguousarray(vectors, dtype=np.float32)
        if x.ndim != 2:
            raise EpgError(f"index needs a [N, d] matrix, got shape {x.shape}")
        if kind not in INDEX_KINDS or kind == "pq":
            raise EpgError(f"unknown index kind '{kind}' for vectors, expected auto, exact or ivf "
                           "(pq searches a map's codes: PQIndex)")
        self.size, self.dim = x.shape
        resolved = ("exact" if self.size <= AUTO_EXACT_MAX else "ivf") if kind == "auto" else kind
        if resolved == "ivf" and self.size < 1000:
            resolved = "exact"
        self.kind: str = resolved
        self.index: faiss.Index
        if resolved == "exact":
            self.index = faiss.IndexFlatIP(self.dim)
        else:
            nlist = ivf_lists(self.size)
            self.index = faiss.index_factory(self.dim, f"IVF{nlist},SQfp16", faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(seed)
            sample = min(self.size, 40 * nlist)
            train = x if sample == self.size else x[np.sort(rng.choice(self.size, sample, replace=False))]
            faiss.extract_index_ivf(self.index).cp.seed = seed
            self.index.train(train)
        self.index.add(x)
        self.nprobe = nprobe

    @property
    def nprobe(self) -> int:
        return self._nprobe

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        self._nprobe = int(value)
        if self.kind == "ivf":
            faiss.extract_index_ivf(self.index).nprobe = self._nprobe

    def search(self, queries: ArrayLike, k: int = 10) -> SearchResult:
        """Top-k nodes for each query row ([q, d] or [d])."""
        q = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        if q.shape[1] != self.dim:
            raise EpgError(f"query embedding is {q.shape[1]}-d but the map's are {self.dim}-d")
        k = max(1, min(int(k), self.size)) if self.size else 1
        if self.size == 0:
            return SearchResult(np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64))
        scores, ids = self.index.search(q, k)
        return SearchResult(scores, ids.astype(np.int64))

    def to_bytes(self) -> NDArray[np.uint8]:
        """The index serialised (to store in a map)."""
        return faiss.serialize_index(self.index)

    @classmethod
    def from_bytes(cls, data: NDArray[np.uint8], nprobe: int = DEFAULT_NPROBE) -> EmbeddingIndex:
        self = cls.__new__(cls)
        try:
            self.index = faiss.deserialize_index(np.asarray(data, dtype=np.uint8))
        except (RuntimeError, MemoryError, ValueError):
            raise MapFileError("the stored search index is corrupt; "
                               "run 'epg index MAP' to rebuild it") from None
        self.size, self.dim = int(self.index.ntotal), int(self.index.d)
        try:
            faiss.extract_index_ivf(self.index)
            self.kind = "ivf"
        except RuntimeError:
            self.kind = "exact"
        self.nprobe = nprobe
        return self


@dataclass
class StoredIndex:
    """What `store_indexes` put in a map for one modality."""

    modality: str
    kind: str
    nodes: int
    nbytes: int
    build_seconds: float


def store_indexes(graph: EmbeddingPoseGraph, kind: IndexKind | Literal["none"] = "auto") -> list[StoredIndex]:
    """Build a search index per modality and keep it in `graph.extras` (saved with the map,
    so loading it is instant); `none` removes stored indexes. Returns what was stored."""
    if kind != "none" and kind not in INDEX_KINDS:
        raise EpgError(f"unknown index kind '{kind}' (expected {', '.join(INDEX_KINDS)} or none)")
    graph.extras = {k: v for k, v in graph.extras.items() if not k.startswith(STORED_INDEX_PREFIX)}
    stored: list[StoredIndex] = []
    if kind == "none":
        return stored
    for modality, embedding in graph.embeddings.items():
        start = time.perf_counter()
        index = EmbeddingIndex(embedding, kind)
        data = index.to_bytes()
        graph.extras[STORED_INDEX_PREFIX + modality] = data
        stored.append(StoredIndex(modality, index.kind, index.size, int(data.nbytes),
                                  time.perf_counter() - start))
    return stored


class PQIndex:
    """Asymmetric-distance inner-product search over product-quantised codes.

    `vectors` (optional, e.g. the map's fp16 rows): the top `rerank` code matches of a query
    are re-scored exactly, so the ranking is exact wherever the true top-k is in the list.
    """

    kind = "pq"

    def __init__(self, codec: PQCodec, codes: ArrayLike, vectors: ArrayLike | None = None,
                 rerank: int = DEFAULT_RERANK) -> None:
        c = np.ascontiguousarray(codes, dtype=np.uint8)
        if c.ndim != 2 or c.shape[1] != codec.code_size:
            raise EpgError(f"codes have shape {c.shape}, expected [N, {codec.code_size}]")
        self.codec = codec
        self.size, self.dim = int(c.shape[0]), codec.dim
        self.index = faiss.IndexPQ(codec.d_out, codec.m, codec.nbits, faiss.METRIC_INNER_PRODUCT)
        faiss.copy_array_to_vector(codec.centroids.ravel(), self.index.pq.centroids)
        self.index.is_trained = True
        if self.size:
            self.index.add_sa_codes(c)
        self.vectors = None if vectors is None else np.asarray(vectors)
        self.rerank = int(rerank)

    def search(self, queries: ArrayLike, k: int = 10) -> SearchResult:
        """Top-k nodes for each query row ([q, d] or [d])."""
        q = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        if q.shape[1] != self.dim:
            raise EpgError(f"query embedding is {q.shape[1]}-d but the map's are {self.dim}-d")
        if self.size == 0:
            return SearchResult(np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64))
        k = max(1, min(int(k), self.size))
        wide = k if self.vectors is None else min(self.size, max(k, self.rerank))
        scores, ids = self.index.search(self.codec.rotate(q), wide)
        ids = ids.astype(np.int64)
        if self.vectors is None:
            return SearchResult(scores, ids)
        out_s = np.full((len(q), k), -np.inf, np.float32)
        out_i = np.full((len(q), k), -1, np.int64)
        for r, (row, query) in enumerate(zip(ids, q)):
            row = row[row >= 0]
            exact = np.asarray(self.vectors[np.sort(row)], np.float32) @ query
            order = np.argsort(-exact, kind="stable")[:k]
            out_s[r, :len(order)], out_i[r, :len(order)] = exact[order], np.sort(row)[order]
        return SearchResult(out_s, out_i)


SearchIndex = EmbeddingIndex | PQIndex
"""Either index; both answer `search(queries, k) -> SearchResult` and have `kind` and `size`."""
