"""Nearest-embedding search over map nodes with FAISS (paper Sec. IV-A: a vector database).

- `exact`: `IndexFlatIP` over float32 copies, the same ranking as a numpy brute force;
- `ivf`: an inverted file with fp16 storage (`IVF{nlist},SQfp16`), nlist ~ 4 sqrt(N), probing
  `nprobe` lists per query: what keeps million-node maps interactive (an exact scan is bound
  by memory bandwidth). Chosen over HNSW (slow to build at 1 M on 2 cores) and IVF-PQ (slow to
  train, lower recall) by measurement, see benchmarks/bench_query.py.
- `pq`: asymmetric distance on a map's product-quantised codes (`epg.graph.codec`), the
  query exact and the nodes decoded through per-query lookup tables (FAISS `IndexPQ`); with
  fp16 vectors at hand, a short list of `rerank` candidates is re-scored exactly.
- `fastscan`: 4-bit product quantisation scanned with SIMD (FAISS `IndexPQFastScan`, d/16
  bytes a node), the best `DEFAULT_RERANK` re-scored exactly from the map's own (fp16,
  memory-mapped) vectors. Measured at 1 M nodes of 768-d city embeddings (bench_scale, one
  thread): 1.4 ms p50 at recall@10 1.00, built in 15 s; IVF reached recall 0.24 at nprobe 16
  and 0.53 at nprobe 256 (30 ms), because embeddings that share their variation across places
  split one place over many lists.
- `auto`: exact below `AUTO_EXACT_MAX` nodes, fastscan above.

A built index serialises to a uint8 array, so `epg index` can store it in the map and loading
is instant.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Literal

import faiss
import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.errors import EpgError, MapFileError
from epg.graph.codec import PQCodec
from epg.graph.epg import STORED_INDEX_PREFIX, EmbeddingPoseGraph
from epg.graph.routes import ROUTE_PREFIX, drop_route_graph, store_route_graph
from epg.io.pages import gather_rows

IndexKind = Literal["auto", "exact", "ivf", "fastscan", "pq"]
INDEX_KINDS: tuple[IndexKind, ...] = ("auto", "exact", "ivf", "fastscan", "pq")
DEFAULT_RERANK = 100
"""Candidates a `pq` search re-scores with fp16 vectors when the map keeps them."""
AUTO_EXACT_MAX = 50_000
DEFAULT_NPROBE = 16
FASTSCAN_TRAIN = 65_536
"""Rows (evenly drawn) a `fastscan` quantiser is trained on."""
_ADD_CHUNK = 131_072
ROUTES = "routes"
"""`StoredIndex.modality` of the stored route graph."""
SHARD_MIN = 1_000_000
"""Nodes a `FastScanShards` shard holds at least: below, handing a scan to another thread
costs what it saves (measured on 2 cores: 1 M nodes 0.63 -> 0.40 ms in two halves)."""


def fastscan_subquantizers(dim: int) -> int:
    """Sub-quantisers of a `fastscan` index, dividing dim: dim / 16 (48 for 768-d) and at least
    32 where dim allows (a 64-d PQ of 4 or 16 sub-quantisers re-ranks too coarse a short list)."""
    target = max(1, dim // 16, min(dim // 2, 32))
    return max(m for m in range(1, target + 1) if dim % m == 0)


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
                 seed: int = 0, rerank: int = DEFAULT_RERANK) -> None:
        shape = np.shape(vectors)
        if len(shape) != 2:
            raise EpgError(f"index needs a [N, d] matrix, got shape {shape}")
        if kind not in INDEX_KINDS or kind == "pq":
            raise EpgError(f"unknown index kind '{kind}' for vectors, expected auto, exact, ivf or "
                           "fastscan (pq searches a map's codes: PQIndex)")
        self.size, self.dim = int(shape[0]), int(shape[1])
        resolved = ("exact" if self.size <= AUTO_EXACT_MAX else "fastscan") if kind == "auto" else kind
        if resolved in ("ivf", "fastscan") and self.size < 1000:
            resolved = "exact"
        self.kind: str = resolved
        self.rerank = int(rerank)
        self.vectors: ArrayLike | None = None
        self.index: faiss.Index
        rng = np.random.default_rng(seed)
        if resolved == "fastscan":
            self.vectors = vectors
            self.index = faiss.IndexPQFastScan(self.dim, fastscan_subquantizers(self.dim), 4,
                                               faiss.METRIC_INNER_PRODUCT)
            rows = np.sort(rng.choice(self.size, min(self.size, FASTSCAN_TRAIN), replace=False))
            self.index.train(np.ascontiguousarray(np.asarray(vectors)[rows], dtype=np.float32))
            for a in range(0, self.size, _ADD_CHUNK):
                self.index.add(np.ascontiguousarray(np.asarray(vectors)[a:a + _ADD_CHUNK], dtype=np.float32))
            self.nprobe = nprobe
            return
        x = np.ascontiguousarray(vectors, dtype=np.float32)
        if resolved == "exact":
            self.index = faiss.IndexFlatIP(self.dim)
        else:
            nlist = ivf_lists(self.size)
            self.index = faiss.index_factory(self.dim, f"IVF{nlist},SQfp16", faiss.METRIC_INNER_PRODUCT)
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
        if self.kind == "fastscan" and self.vectors is not None:
            _, ids = self.index.search(q, min(self.size, max(k, self.rerank)))
            return rerank_exactly(self.vectors, q, ids.astype(np.int64), k)
        scores, ids = self.index.search(q, k)
        return SearchResult(scores, ids.astype(np.int64))

    def to_bytes(self) -> NDArray[np.uint8]:
        """The index serialised (to store in a map)."""
        return faiss.serialize_index(self.index)

    @classmethod
    def from_bytes(cls, data: NDArray[np.uint8], nprobe: int = DEFAULT_NPROBE,
                   vectors: ArrayLike | None = None, rerank: int = DEFAULT_RERANK) -> EmbeddingIndex:
        """A stored index; a `fastscan` one re-ranks with `vectors` (the map's embeddings)."""
        self = cls.__new__(cls)
        self.vectors, self.rerank = vectors, int(rerank)
        try:
            self.index = faiss.deserialize_index(np.asarray(data, dtype=np.uint8))
        except (RuntimeError, MemoryError, ValueError):
            raise MapFileError("the stored search index is corrupt; "
                               "run 'epg index MAP' to rebuild it") from None
        self.size, self.dim = int(self.index.ntotal), int(self.index.d)
        if isinstance(self.index, faiss.IndexPQFastScan):
            self.kind = "fastscan"
            if vectors is None or np.shape(vectors) != (self.size, self.dim):
                raise MapFileError("the stored fastscan index does not match the map's embeddings; "
                                   "run 'epg index MAP' to rebuild it")
        else:
            try:
                faiss.extract_index_ivf(self.index)
                self.kind = "ivf"
            except RuntimeError:
                self.kind = "exact"
        self.nprobe = nprobe
        return self


@dataclass
class StoredIndex:
    """What `store_indexes` put in a map for one modality (or the route graph: `ROUTES`)."""

    modality: str
    kind: str
    nodes: int
    nbytes: int
    build_seconds: float

    def describe(self) -> str:
        """One line for people (`epg index`, `epg merge`)."""
        return (f"{self.modality}: {self.kind} index over {self.nodes} nodes, "
                f"{self.nbytes / 1e6:.2f} MB, built in {self.build_seconds:.1f} s")


def store_indexes(graph: EmbeddingPoseGraph, kind: IndexKind | Literal["none"] = "auto") -> list[StoredIndex]:
    """Build a search index per modality and the contracted route graph (`epg.graph.routes`)
    and keep them in `graph.extras` (saved with the map, so loading them is instant); `none`
    removes both. A modality kept only as codes gets a `CodeScanIndex` where its codes alone
    would be scanned too slowly (`_index_to_store`). Returns what was stored, the route graph
    last (modality `ROUTES`)."""
    if kind != "none" and kind not in INDEX_KINDS:
        raise EpgError(f"unknown index kind '{kind}' (expected {', '.join(INDEX_KINDS)} or none)")
    graph.extras = {k: v for k, v in graph.extras.items() if not k.startswith(STORED_INDEX_PREFIX)}
    drop_route_graph(graph)
    stored: list[StoredIndex] = []
    if kind == "none":
        return stored
    for modality in [*graph.embeddings, *(m for m in sorted(graph.codes) if m not in graph.embeddings)]:
        start = time.perf_counter()
        index = _index_to_store(graph, modality, kind)
        if index is None:
            continue
        data = index.to_bytes()
        graph.extras[STORED_INDEX_PREFIX + modality] = data
        stored.append(StoredIndex(modality, index.kind, index.size, int(data.nbytes),
                                  time.perf_counter() - start))
    start = time.perf_counter()
    chains = store_route_graph(graph)
    nbytes = sum(v.nbytes for k, v in graph.extras.items() if k.startswith(ROUTE_PREFIX))
    stored.append(StoredIndex(ROUTES, f"contracted ({len(chains.junction)} junctions)", len(graph),
                              int(nbytes), time.perf_counter() - start))
    return stored


def _index_to_store(graph: EmbeddingPoseGraph, modality: str, kind: IndexKind
                    ) -> EmbeddingIndex | CodeScanIndex | None:
    """The index `store_indexes` keeps for `modality`: over its fp16 rows, or for a modality
    kept only as codes a `CodeScanIndex` (`auto` above AUTO_EXACT_MAX nodes, or `fastscan`);
    None where a codes-only modality is searched on its codes directly (`pq`)."""
    if modality in graph.embeddings:
        return EmbeddingIndex(graph.embeddings[modality], kind)
    size = len(graph)
    if (kind == "fastscan" and size >= 1000) or (kind == "auto" and size > AUTO_EXACT_MAX):
        return CodeScanIndex(graph.codecs[modality], graph.stored_codes(modality))
    return None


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
        return rerank_exactly(self.vectors, q, ids, k)


def rerank_exactly(vectors: ArrayLike, queries: NDArray[np.float32], candidates: NDArray[np.int64],
                   k: int) -> SearchResult:
    """The best `k` of each query's `candidates` (ids, -1 = none) by exact inner product with
    their rows of `vectors` (read in id order, kind to a memory-mapped file)."""
    return rescore(lambda rows: np.asarray(np.asarray(vectors)[rows], np.float32), queries, candidates, k)


def rescore(read: Callable[[NDArray[np.int64]], NDArray[np.float32]], queries: NDArray[np.float32],
            candidates: NDArray[np.int64], k: int) -> SearchResult:
    """The best `k` of each query's `candidates` (ids, -1 = none) by inner product with the
    rows `read(ids)` gives (ids ascending)."""
    out_s = np.full((len(queries), k), -np.inf, np.float32)
    out_i = np.full((len(queries), k), -1, np.int64)
    for r, (row, query) in enumerate(zip(candidates, queries)):
        row = np.sort(row[row >= 0])
        exact = read(row) @ query
        order = np.argsort(-exact, kind="stable")[:k]
        out_s[r, :len(order)], out_i[r, :len(order)] = exact[order], row[order]
    return SearchResult(out_s, out_i)


def scan_shards(size: int) -> int:
    """Shards one query's fast scan of `size` nodes is split into: one per core this process
    may run on, each of at least SHARD_MIN nodes."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(cores, size // SHARD_MIN))


def _code_bytes(index: faiss.IndexPQFastScan) -> NDArray[np.uint8]:
    """The packed codes of a fast-scan index as a writable view (no copy)."""
    return faiss.rev_swig_ptr(index.codes.get(), index.codes.size())


def _blocks(index: faiss.IndexPQFastScan) -> int:
    """Packed blocks of `bbs` codes in a fast-scan index (the last one padded)."""
    return -(-index.ntotal // index.bbs)


def _fastscan_like(index: faiss.IndexPQFastScan, blocks: int, ntotal: int) -> faiss.IndexPQFastScan:
    """A fast-scan index with `index`'s quantiser and room for `blocks` packed blocks."""
    out = faiss.IndexPQFastScan(index.d, index.M, index.nbits, index.metric_type, index.bbs)
    out.pq = index.pq
    out.is_trained = True
    out.ntotal = ntotal
    out.ntotal2 = blocks * index.bbs  # type: ignore[attr-defined]  # (missing from FAISS's stubs)
    out.codes.resize(blocks * index.bbs * index.M2 // 2)
    return out


class FastScanShards:
    """An `IndexPQFastScan` split by node ranges (whole blocks of `bbs` codes, copied once,
    the original then dropped) into `parts` shards that one search scans in parallel
    threads (FAISS releases the GIL, and scans a single query on one core), their top-k
    merged by score: the same candidates the whole index gives, in a fraction of the time."""

    def __init__(self, index: faiss.IndexPQFastScan, parts: int) -> None:
        blocks = _blocks(index)
        block_bytes = index.bbs * index.M2 // 2
        codes = _code_bytes(index)
        bounds = [blocks * i // parts for i in range(parts + 1)]
        self.d, self.ntotal = index.d, index.ntotal
        self.starts = [b * index.bbs for b in bounds[:-1]]
        self.shards: list[faiss.IndexPQFastScan] = []
        for a, b in pairwise(bounds):
            shard = _fastscan_like(index, b - a, min(index.ntotal, b * index.bbs) - a * index.bbs)
            _code_bytes(shard)[:] = codes[a * block_bytes:b * block_bytes]
            self.shards.append(shard)
        self._pool = ThreadPoolExecutor(parts - 1, thread_name_prefix="fastscan")

    def search(self, queries: NDArray[np.float32], k: int) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
        """Top-k (scores, ids; -1 = none) of each query row over all shards."""
        pending = [self._pool.submit(shard.search, queries, k) for shard in self.shards[1:]]
        found = [self.shards[0].search(queries, k), *(p.result() for p in pending)]
        scores = np.concatenate([s for s, _ in found], axis=1)
        ids = np.concatenate([np.where(i >= 0, i + start, -1) for (_, i), start in zip(found, self.starts)],
                             axis=1)
        best = np.argsort(-scores, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(scores, best, axis=1), np.take_along_axis(ids, best, axis=1)

    def joined(self) -> faiss.IndexPQFastScan:
        """The shards as one index again (what `to_bytes` stores: the format of an unsplit one)."""
        first = self.shards[0]
        whole = _fastscan_like(first, sum(_blocks(s) for s in self.shards), self.ntotal)
        _code_bytes(whole)[:] = np.concatenate([_code_bytes(s) for s in self.shards])
        return whole


class CodeScanIndex:
    """`fastscan` for a modality a map keeps only as codes (10 M nodes have no fp16 rows to
    re-rank with): a 4-bit fast-scan PQ of the codes' reconstructions in the codec's rotated
    space (`fastscan_subquantizers(d)` / 2 bytes a node), the best `rerank` re-scored with
    their codes (the inner product with the decoded vector, what `pq` ranks by). Built in
    chunks from the codes, so no [N, d] matrix is ever held. Scanned in `shards` parallel
    parts (`FastScanShards`; default `scan_shards`) where the map is large enough."""

    kind = "fastscan"

    def __init__(self, codec: PQCodec, codes: NDArray[np.uint8], rerank: int = DEFAULT_RERANK,
                 seed: int = 0, index: faiss.IndexPQFastScan | None = None,
                 shards: int | None = None) -> None:
        if codes.ndim != 2 or codes.shape[1] != codec.code_size:
            raise EpgError(f"codes have shape {codes.shape}, expected [N, {codec.code_size}]")
        self.codec, self.codes, self.rerank = codec, codes, int(rerank)
        self.size, self.dim = int(codes.shape[0]), codec.dim
        if index is None:
            index = faiss.IndexPQFastScan(codec.d_out, fastscan_subquantizers(codec.d_out), 4,
                                          faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(seed)
            rows = np.sort(rng.choice(self.size, min(self.size, FASTSCAN_TRAIN), replace=False))
            index.train(codec.decode_rotated(codes[rows]))
            for a in range(0, self.size, _ADD_CHUNK):
                index.add(codec.decode_rotated(codes[a:a + _ADD_CHUNK]))
        parts = scan_shards(self.size) if shards is None else max(1, min(int(shards), self.size // index.bbs))
        self.index: faiss.IndexPQFastScan | FastScanShards = (
            FastScanShards(index, parts) if parts > 1 else index)

    def search(self, queries: ArrayLike, k: int = 10) -> SearchResult:
        """Top-k nodes for each query row ([q, d] or [d])."""
        q = self.codec.rotate(queries)
        if self.size == 0:
            return SearchResult(np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64))
        k = max(1, min(int(k), self.size))
        _, ids = self.index.search(q, min(self.size, max(k, self.rerank)))
        return rescore(lambda rows: self.codec.decode_rotated(gather_rows(self.codes, rows)), q,
                       ids.astype(np.int64), k)

    def to_bytes(self) -> NDArray[np.uint8]:
        """The index serialised as one `IndexPQFastScan` (shards joined: the stored format is one
        whatever the cores)."""
        index = self.index.joined() if isinstance(self.index, FastScanShards) else self.index
        return faiss.serialize_index(index)

    @classmethod
    def from_bytes(cls, data: NDArray[np.uint8], codec: PQCodec, codes: NDArray[np.uint8],
                   rerank: int = DEFAULT_RERANK, shards: int | None = None) -> CodeScanIndex:
        """A stored index over `codes` (the map's); a clear error when it does not match them."""
        try:
            index = faiss.deserialize_index(np.asarray(data, dtype=np.uint8))
        except (RuntimeError, MemoryError, ValueError):
            raise MapFileError("the stored search index is corrupt; "
                               "run 'epg index MAP' to rebuild it") from None
        if (not isinstance(index, faiss.IndexPQFastScan) or index.ntotal != len(codes)
                or index.d != codec.d_out):
            raise MapFileError("the stored search index does not match the map's codes; "
                               "run 'epg index MAP' to rebuild it")
        return cls(codec, codes, rerank, index=index, shards=shards)


SCAN_QUERY_BLOCK = 256
"""Queries `exact_scan` scores against a tile at once (the last block padded with zeros)."""
SCAN_TILE = 1024
"""Rows `exact_scan` scores at once: every product it makes has the same shape
([SCAN_QUERY_BLOCK, d] x [d, SCAN_TILE], the map's last tile padded with zeros), so a row's
score does not depend on how the rows were chunked (a BLAS product's rounding depends on its
shape: one product over a whole chunk would score a row differently in another chunking)."""

_HEAP_ROWS = 64
"""Queries whose heaps one FAISS `addn` call feeds: 64 x SCAN_TILE scores stay below the size
(100,000) from which FAISS spreads the call over OpenMP threads, which cost 3-30 times the
work itself on 2 busy cores (measured 2026-12-25: 20 ns a score in a calibration, 0.64 alone)."""


def exact_scan(chunks: Iterable[ArrayLike], queries: ArrayLike, k: int) -> SearchResult:
    """Exact top-k by inner product of each query row over the rows `chunks` gives in turn (a
    map's rows in node order, e.g. `EmbeddingPoseGraph.embedding_chunks`), holding one chunk,
    one float32 tile of SCAN_TILE rows and one block of scores at a time, whatever the rows'
    number: an `exact` `EmbeddingIndex`'s answer over all of them without its float32 copy of
    all. The same answer whatever the chunking (SCAN_TILE), bit for bit; each query keeps a
    FAISS heap of its best k (ids -1, scores -inf where fewer rows exist) fed in row order
    and sorted as FAISS sorts its own, so ties resolve as in a FAISS search of the whole. The
    scores are those of FAISS's within float rounding (it computes them another way)."""
    q = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
    blocks = -(-len(q) // SCAN_QUERY_BLOCK)
    padded = np.zeros((blocks * SCAN_QUERY_BLOCK, q.shape[1]), np.float32)
    padded[:len(q)] = q
    heap = faiss.ResultHeap(len(q), max(1, int(k)), keep_max=True)
    tile = np.zeros((SCAN_TILE, q.shape[1]), np.float32)
    filled = start = 0
    for chunk in chunks:
        rows = np.asarray(chunk)
        if rows.ndim != 2 or rows.shape[1] != q.shape[1]:
            raise EpgError(f"query embedding is {q.shape[1]}-d but the map's are {rows.shape[-1]}-d")
        taken = 0
        while taken < len(rows):
            n = min(SCAN_TILE - filled, len(rows) - taken)
            tile[filled:filled + n] = rows[taken:taken + n]
            filled, taken = filled + n, taken + n
            if filled == SCAN_TILE:
                _score_tile(heap, padded, tile, filled, start)
                start, filled = start + filled, 0
    if filled:
        tile[filled:] = 0.0
        _score_tile(heap, padded, tile, filled, start)
        start += filled
    heap.finalize()
    keep = min(heap.k, start)
    return SearchResult(np.where(heap.I >= 0, heap.D, -np.inf).astype(np.float32)[:, :keep],
                        heap.I[:, :keep].copy())


def _score_tile(heap: faiss.ResultHeap, queries: NDArray[np.float32], tile: NDArray[np.float32],
                rows: int, start: int) -> None:
    """Feed `heap` the scores of the first `rows` rows of `tile` (node ids from `start`) with
    each block of SCAN_QUERY_BLOCK `queries` (padded: the last block's extra rows unused)."""
    for a in range(0, heap.nq, SCAN_QUERY_BLOCK):
        scores = queries[a:a + SCAN_QUERY_BLOCK] @ tile.T
        for b in range(a, min(a + SCAN_QUERY_BLOCK, heap.nq), _HEAP_ROWS):
            used = np.ascontiguousarray(scores[b - a:min(b - a + _HEAP_ROWS, heap.nq - a), :rows])
            heap.heaps.addn(rows, faiss.swig_ptr(used), start, b, len(used))


SearchIndex = EmbeddingIndex | PQIndex | CodeScanIndex
"""Either index; both answer `search(queries, k) -> SearchResult` and have `kind` and `size`."""

SCORE_TOLERANCE = 0.02
"""How far beyond [-1, 1] a cosine of a map's fp16 unit rows with a unit query may stray (a
node's own image gives 1.0001); anything further comes from a damaged embedding (one exponent
bit flipped makes a component 2^k times larger, and that node the top hit of every query)."""
APPROXIMATE_SCORE_TOLERANCE = 0.1
"""The same for scores of decoded codes (a `pq` search without fp16 re-ranking)."""


def check_scores(result: SearchResult, tolerance: float = SCORE_TOLERANCE,
                 path: str | Path | None = None) -> SearchResult:
    """`result` when every score is a finite cosine within `tolerance` of [-1, 1]; else one
    MapFileError naming the node (a damaged map is never answered from)."""
    scores = result.scores[result.ids >= 0]
    bad = ~np.isfinite(scores) | (np.abs(scores) > 1.0 + tolerance)
    if bad.any():
        node = int(result.ids[result.ids >= 0][np.flatnonzero(bad)[0]])
        value = float(scores[np.flatnonzero(bad)[0]])
        raise MapFileError(f"node {node} scores {value:.4g}, which no intact map gives (cosines lie in "
                           "[-1, 1]): its embedding is damaged; run 'epg verify'", path)
    return result


class MapIndex:
    """A map's search index whose answers are checked (`check_scores`) before anyone ranks them."""

    def __init__(self, index: SearchIndex, path: str | Path | None = None) -> None:
        """`path`: the map file (named in the error)."""
        self.index = index
        self.path = path
        approximate = isinstance(index, CodeScanIndex) or (
            isinstance(index, PQIndex) and index.vectors is None)
        self.tolerance = APPROXIMATE_SCORE_TOLERANCE if approximate else SCORE_TOLERANCE

    @property
    def kind(self) -> str:
        return self.index.kind

    @property
    def size(self) -> int:
        return self.index.size

    @property
    def dim(self) -> int:
        return self.index.dim

    def search(self, queries: ArrayLike, k: int = 10) -> SearchResult:
        """Top-k nodes for each query row ([q, d] or [d]); MapFileError on impossible scores."""
        return check_scores(self.index.search(queries, k), self.tolerance, self.path)
