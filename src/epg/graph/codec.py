"""Compressed node embeddings: OPQ + PQ product quantisation (FAISS), trained on the map itself.

A codec turns each [d] embedding into `code_size` uint8 bytes: an orthonormal rotation
(`OPQMatrix`, learnt so the sub-vectors are balanced; identity for plain `pq`) followed by a
`ProductQuantizer` with `m` sub-quantisers of `2**nbits` centroids each. Queries are compared
with the codes by asymmetric distance (the query stays exact, see `epg.tasks.index.PQIndex`).

The map stores, per modality, the codes (`code/<modality>` uint8 [N, code_size]), the codec's
arrays (`codec/<modality>/rotation` float32 [d_out, d], `codec/<modality>/centroids` float32
[m, 2**nbits, d_out / m]) and a JSON record in the header's `codecs` field (kind, format,
dim, m, nbits, code_size, trained_on), checked on load.

Small maps (decided and measured, see the README): an 8-bit codebook has 256 centroids, more
than a small map has nodes. Below 256 nodes the codec uses `floor(log2(N))` bits per
sub-quantiser (so k-means has at least one node per centroid; the codes then reproduce the
nodes almost exactly). Where the codebook outweighs the bytes the codes save (below about
2,000 nodes at 768 or 512 dimensions) a map keeps fp16 unless compression is forced. OPQ
needs at least d_out nodes (fewer: plain PQ, recorded as `pq`); below `MIN_CODEC_NODES`
nodes a map always keeps fp16. Sub-vectors that would be shorter than one value (d < m) use
m = d; a d that m does not divide is zero-padded by the rotation (`d_out`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import faiss
import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.errors import EpgError, MapFileError
from epg.io.pages import gather_rows, scan_chunks

CODEC_KINDS = ("opq-pq", "pq")
"""Codec kinds this version reads."""
CODEC_FORMAT = 1
MIN_CODEC_NODES = 16
"""Maps with fewer nodes keep fp16: a 4-bit codebook cannot be trained on them."""
MAX_TRAIN_POINTS = 5_000
"""Training sample (evenly spaced nodes): ~20 per centroid at 8 bits. Training cost grows
linearly with it (10 k points took minutes for 768-d on the shared 2-core machine)."""
PQ_ITERATIONS = 15
OPQ_ITERATIONS = 8
OPQ_FIRST_PQ_ITERATIONS = 10
"""k-means iterations of OPQ's first PQ fit (FAISS's default 40 dominated training time)."""
TRAIN_SPAN_BYTES = 16 << 20
"""A memory-mapped map's training rows are read this many bytes of it at a time, the pages
released after each (`epg.io.pages.gather_rows`)."""
DECODE_CHUNK = 65536
"""Rows `PQCodec.decode` reconstructs at once (a decode in these chunks gives its bytes)."""
SPEC_PATTERN = re.compile(r"^(opq|pq)(\d+)(?:x(\d+))?$")


class CodecError(EpgError):
    """A codec name or record that this version cannot use."""


MAX_SUB_QUANTIZERS = 1024
MAX_NBITS = 8
"""Codes are uint8: at most 8 bits per sub-quantiser."""


@dataclass(frozen=True)
class CodecSpec:
    """What `--codec opq64` asks for: OPQ or not, bytes (sub-quantisers) per modality, bits."""

    opq: bool = True
    m: int = 64
    nbits: int = 8

    @classmethod
    def parse(cls, text: str) -> CodecSpec:
        """`opq64`, `pq32`, `opq64x6` (6 bits per sub-quantiser)."""
        match = SPEC_PATTERN.match(text.strip().lower())
        if match is None:
            raise CodecError(f"unknown codec '{text}'; expected opqM or pqM (e.g. opq64, pq32, "
                             "opq64x6 for 6-bit codes)")
        m, nbits = int(match.group(2)), int(match.group(3) or 8)
        if not 1 <= m <= MAX_SUB_QUANTIZERS or not 1 <= nbits <= MAX_NBITS:
            raise CodecError(f"codec '{text}': need 1 <= M <= {MAX_SUB_QUANTIZERS} sub-quantisers "
                             f"and 1..{MAX_NBITS} bits")
        return cls(opq=match.group(1) == "opq", m=m, nbits=nbits)

    @property
    def name(self) -> str:
        return f"{'opq' if self.opq else 'pq'}{self.m}" + (f"x{self.nbits}" if self.nbits != 8 else "")


def bits_for(n: int, nbits: int) -> int:
    """Bits per sub-quantiser for a map of n nodes: at most floor(log2 n) (one node per centroid)."""
    return int(max(1, min(nbits, math.floor(math.log2(max(n, 2))))))


@dataclass
class PQCodec:
    """A trained OPQ/PQ codec for [d] float vectors; codes are uint8 [code_size]."""

    dim: int
    m: int
    nbits: int
    opq: bool
    rotation: NDArray[np.float32]
    """[d_out, d]: x -> rotation @ x (orthonormal columns; zero-pads when d_out > d)."""
    centroids: NDArray[np.float32]
    """[m, 2**nbits, d_out / m]."""
    trained_on: int = 0

    def __post_init__(self) -> None:
        self.rotation = np.ascontiguousarray(self.rotation, dtype=np.float32)
        self.centroids = np.ascontiguousarray(self.centroids, dtype=np.float32)
        if self.rotation.shape[1] != self.dim or self.rotation.shape[0] % self.m:
            raise MapFileError(f"codec rotation has shape {self.rotation.shape} for {self.dim}-d "
                               f"vectors and {self.m} sub-quantisers")
        if self.centroids.shape != (self.m, 1 << self.nbits, self.d_out // self.m):
            raise MapFileError(f"codec centroids have shape {self.centroids.shape}, expected "
                               f"({self.m}, {1 << self.nbits}, {self.d_out // self.m})")
        self._pq: Any = None

    @property
    def kind(self) -> str:
        return "opq-pq" if self.opq else "pq"

    @property
    def name(self) -> str:
        return CodecSpec(self.opq, self.m, self.nbits).name

    @property
    def d_out(self) -> int:
        return int(self.rotation.shape[0])

    @property
    def code_size(self) -> int:
        return (self.m * self.nbits + 7) // 8

    @property
    def state_bytes(self) -> int:
        return int(self.rotation.nbytes + self.centroids.nbytes)

    def quantizer(self) -> Any:
        """The FAISS ProductQuantizer holding these centroids (in the rotated space)."""
        if self._pq is None:
            pq = faiss.ProductQuantizer(self.d_out, self.m, self.nbits)
            faiss.copy_array_to_vector(self.centroids.ravel(), pq.centroids)
            self._pq = pq
        return self._pq

    def rotate(self, x: ArrayLike) -> NDArray[np.float32]:
        """Vectors [n, d] in the quantiser's space [n, d_out] (inner products preserved)."""
        v = np.ascontiguousarray(np.atleast_2d(x), dtype=np.float32)
        if v.shape[1] != self.dim:
            raise EpgError(f"codec is for {self.dim}-d vectors, got {v.shape[1]}-d")
        return np.ascontiguousarray(v @ self.rotation.T)

    def encode(self, x: ArrayLike, chunk: int = 65536) -> NDArray[np.uint8]:
        """Codes [n, code_size] of vectors [n, d], in chunks: a memory-mapped input (a map's fp16
        rows) is read once with each chunk's pages released after it is encoded
        (`epg.io.pages.scan_chunks`), so the process holds one chunk of it, not the map."""
        rows = x if isinstance(x, np.ndarray) else np.asarray(x)
        out = np.empty((len(rows), self.code_size), np.uint8)
        for i, part in enumerate(scan_chunks(rows, chunk)):  # the generator releases each chunk
            out[i * chunk:(i + 1) * chunk] = self.quantizer().compute_codes(self.rotate(np.asarray(part)))
        return out

    def decode_rotated(self, codes: ArrayLike) -> NDArray[np.float32]:
        """Reconstructed vectors [n, d_out] of codes in the quantiser's space: `decode` without
        the rotation back (a d x d product per row); inner products with `rotate`d queries
        equal those of `decode`d vectors with the queries."""
        c = np.ascontiguousarray(np.atleast_2d(np.asarray(codes, dtype=np.uint8)))
        return np.asarray(self.quantizer().decode(c), np.float32)

    def decode(self, codes: ArrayLike, dtype: Any = np.float32, chunk: int = DECODE_CHUNK) -> NDArray[Any]:
        """Reconstructed vectors [n, d] of codes [n, code_size] (in chunks, as `dtype`)."""
        c = np.atleast_2d(np.asarray(codes, dtype=np.uint8))
        out = np.empty((len(c), self.dim), dtype)
        for a in range(0, len(c), chunk):
            part = self.quantizer().decode(np.ascontiguousarray(c[a:a + chunk]))
            out[a:a + chunk] = part @ self.rotation
        return out

    def record(self) -> dict[str, Any]:
        """The JSON record stored in the map header's `codecs` field."""
        return {"kind": self.kind, "format": CODEC_FORMAT, "name": self.name, "dim": self.dim,
                "m": self.m, "nbits": self.nbits, "d_out": self.d_out, "code_size": self.code_size,
                "trained_on": self.trained_on}

    def state(self) -> dict[str, NDArray[np.float32]]:
        return {"rotation": self.rotation, "centroids": self.centroids}

    @classmethod
    def from_saved(cls, record: dict[str, Any], state: dict[str, NDArray[Any]]) -> PQCodec:
        """The codec of a map's header record and arrays; a clear error for unknown codecs."""
        check_record(record)
        missing = [k for k in ("rotation", "centroids") if k not in state]
        if missing:
            raise MapFileError(f"codec '{record.get('name')}' lacks its arrays {missing}")
        codec = cls(dim=int(record["dim"]), m=int(record["m"]), nbits=int(record["nbits"]),
                    opq=record["kind"] == "opq-pq", rotation=np.asarray(state["rotation"]),
                    centroids=np.asarray(state["centroids"]),
                    trained_on=int(record.get("trained_on", 0)))
        if codec.code_size != int(record.get("code_size", codec.code_size)):
            raise MapFileError(f"codec '{record.get('name')}' record says {record['code_size']} "
                               f"bytes per code, its arrays give {codec.code_size}")
        return codec


def check_record(record: Any) -> None:
    """Refuse a codec record this version cannot decode (another kind or format version)."""
    from epg import __version__

    if not isinstance(record, dict):
        raise MapFileError("map header 'codecs' entry is not an object")
    kind, fmt = record.get("kind"), record.get("format")
    if kind not in CODEC_KINDS:
        raise MapFileError(f"map uses the codec '{kind}', unknown to epg {__version__} "
                           f"(it reads {', '.join(CODEC_KINDS)}); upgrade epg or rebuild the map")
    if fmt != CODEC_FORMAT:
        raise MapFileError(f"map codec '{kind}' has format {fmt}; epg {__version__} reads "
                           f"format {CODEC_FORMAT}; upgrade epg or rebuild the map")
    for key in ("dim", "m", "nbits"):
        if not isinstance(record.get(key), int):
            raise MapFileError(f"map codec '{kind}' record lacks an integer '{key}'")


def train_codec(vectors: ArrayLike, spec: CodecSpec = CodecSpec(), seed: int = 0,
                max_train: int = MAX_TRAIN_POINTS) -> PQCodec:
    """Fit OPQ (when `spec.opq`) and PQ on `vectors` [n, d] (deterministic for a seed)."""
    x = np.asarray(vectors)
    if x.ndim != 2 or x.shape[0] < MIN_CODEC_NODES:
        raise CodecError(f"a codec needs at least {MIN_CODEC_NODES} vectors to train on, got "
                         f"{x.shape[0] if x.ndim == 2 else 0}")
    n, d = x.shape
    m = min(spec.m, d)
    nbits = bits_for(n, spec.nbits)
    d_out = -(-d // m) * m
    rows = np.unique(np.linspace(0, n - 1, min(n, max_train)).astype(np.int64))
    train = np.ascontiguousarray(gather_rows(x, rows, TRAIN_SPAN_BYTES), dtype=np.float32)
    use_opq = spec.opq and len(rows) >= d_out
    if use_opq:
        opq = faiss.OPQMatrix(d, m, d_out)
        opq.niter = OPQ_ITERATIONS
        opq.niter_pq_0 = OPQ_FIRST_PQ_ITERATIONS
        inner = faiss.ProductQuantizer(d_out, m, nbits)
        inner.cp.seed = seed
        inner.cp.min_points_per_centroid = 1  # small maps: fewer bits already; no warning
        opq.pq = inner  # OPQ's own PQ uses the codec's bits (256 centroids need >= 256 nodes)
        opq.train(train)
        rotation = faiss.vector_to_array(opq.A).reshape(d_out, d).astype(np.float32)
    else:
        rotation = np.eye(d_out, d, dtype=np.float32)
    pq = faiss.ProductQuantizer(d_out, m, nbits)
    pq.cp.seed = seed
    pq.cp.min_points_per_centroid = 1
    pq.cp.niter = PQ_ITERATIONS
    pq.train(np.ascontiguousarray(train @ rotation.T))
    centroids = faiss.vector_to_array(pq.centroids).reshape(m, 1 << nbits, d_out // m)
    return PQCodec(dim=d, m=m, nbits=nbits, opq=use_opq, rotation=rotation, centroids=centroids,
                   trained_on=len(rows))


def codebook_bytes(n: int, dim: int, spec: CodecSpec) -> int:
    """Bytes of the codec arrays a map of n nodes and dim-d vectors would store."""
    m = min(spec.m, dim)
    d_out = -(-dim // m) * m
    return 4 * (d_out * dim + (1 << bits_for(n, spec.nbits)) * d_out)


def saves_bytes(n: int, dim: int, spec: CodecSpec) -> bool:
    """Whether codes plus codebook are smaller than the n fp16 vectors they replace."""
    m = min(spec.m, dim)
    code = (m * bits_for(n, spec.nbits) + 7) // 8
    return n * code + codebook_bytes(n, dim, spec) < n * dim * 2


def codec_changes(codec: PQCodec, spec: CodecSpec, nodes: int) -> str:
    """Why a trained codec differs from the one asked for (empty when it does not)."""
    notes = []
    if codec.m < spec.m:
        notes.append(f"{codec.m} B instead of {spec.m}: one sub-quantiser per dimension at most")
    if spec.opq and not codec.opq:
        notes.append(f"no OPQ rotation: it needs {codec.d_out} training nodes, the map has {nodes}")
    if codec.nbits < spec.nbits:
        notes.append(f"{codec.nbits} bits instead of {spec.nbits}: {nodes} nodes < "
                     f"{1 << spec.nbits} centroids")
    return f" (asked for {spec.name}; {'; '.join(notes)})" if notes else ""
