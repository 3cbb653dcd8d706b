"""VLAD aggregation of dense local descriptors, then a whitened PCA: shared by every
localization encoder (`dinov2-vlad`, `effnet-vlad`, `rootsift-vlad`).

Recipe (AnyLoc): per-image local descriptors [n_i, D], each L2-normalised; a vocabulary of K
centroids from cosine (spherical) k-means on a memory-bounded sample of the map's descriptors
(an equal share per image); hard assignment; per-cluster residual sums; intra-normalisation
(L2 per cluster; an empty cluster stays zero); global L2 -> K*D values. A PCA, whitened,
fitted on the map's node VLADs, reduces that to `pca_dim` and is followed by a final L2.
Whitening (dividing each component by its regularised standard deviation) is an option: the
paper recipe (`dinov2-vlad`) uses it; on 7-Scenes (500 nodes, 499 components) it cost the
offline encoders 0.5-3 points of R@1, so `effnet-vlad` and `rootsift-vlad` default to plain PCA.

PCA size: a map of n nodes has at most n - 1 informative directions, so the fitted embedding
has `min(pca_dim, n - 1, K*D)` values (known once `fit_map` has run; `dim` says so).

Implementation choices: faiss k-means, seeded and run on one thread (the result then does not
depend on the machine's thread count, and on a busy 2-core machine OpenMP made it 10x slower:
200k x 112 descriptors train in 1 s on one thread, 10 s on two);
PCA by an eigendecomposition of the smaller of the Gram / covariance matrices in float64
(for a few thousand 49152-d VLADs that is 15x faster than an SVD and exact; the fitted mean,
components and scales are plain arrays, so a map reloads bit for bit).
"""

from __future__ import annotations

import hashlib
import json
from abc import abstractmethod
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import faiss
import numpy as np
from numpy.typing import NDArray

from epg.encoders.base import Encoder, l2_normalize
from epg.errors import EncoderError

DEFAULT_CLUSTERS = 32
DEFAULT_PCA_DIM = 512
DEFAULT_MAX_VOCAB_DESCRIPTORS = 200_000
KMEANS_ITERATIONS = 25
VOCAB_FORMAT = "epg-vlad-vocabulary-1"
FIT_MEMO_BYTES = 256 << 20
"""Local descriptors a vocabulary fit keeps for the map's encoding pass that follows
(`DescriptorMemo`): at most this many bytes, so a build over large images or a ViT stays
bounded (the demo's 88 frames need 9 MB)."""


def sample_descriptors(descriptors: Iterable[NDArray[Any]], max_total: int = 200_000,
                       seed: int = 0) -> NDArray[np.float32]:
    """A uniform sample of at most `max_total` rows with an equal share per image.

    Streams: memory stays near `max_total` rows however many images come in. Each image keeps
    a random subset of `cap` rows; when the pool overflows, `cap` halves for every image.
    """
    rng = np.random.default_rng(seed)
    kept: list[NDArray[np.float32]] = []
    cap, total = int(max_total), 0
    for d in descriptors:
        d = np.asarray(d, dtype=np.float32)
        if d.ndim != 2:
            raise EncoderError(f"local descriptors must be [n, D], got shape {d.shape}")
        chunk = d[rng.permutation(len(d))[:cap]]
        kept.append(chunk)
        total += len(chunk)
        while total > max_total and cap > 1:
            cap = max(1, cap // 2)
            kept = [k[:cap] for k in kept]
            total = sum(len(k) for k in kept)
    if not kept:
        raise EncoderError("no images to fit a VLAD vocabulary on")
    pool = np.concatenate(kept)
    if len(pool) > max_total:
        pool = pool[rng.choice(len(pool), max_total, replace=False)]
    return pool


def image_digest(image: NDArray[Any]) -> bytes:
    """A digest of an image's pixels, shape and dtype: equal digests, equal images."""
    a = np.ascontiguousarray(image)
    digest = hashlib.blake2b(f"{a.dtype.str}{a.shape}".encode(), digest_size=20)
    digest.update(a.view(np.uint8).data if a.size else b"")
    return digest.digest()


class DescriptorMemo:
    """Local descriptors of images, by pixel digest, up to `max_bytes`: a build fits the
    vocabulary on node frames and then encodes the same frames, and a network's output for an
    image does not depend on the batch it came in (checked bit for bit on ONNX Runtime), so
    the second pass reuses the first's descriptors. Each is handed out once."""

    def __init__(self, max_bytes: int = FIT_MEMO_BYTES) -> None:
        self.max_bytes = int(max_bytes)
        self.nbytes = 0
        self._kept: dict[bytes, NDArray[np.float32]] = {}

    def keep(self, image: NDArray[Any], descriptors: NDArray[np.float32]) -> None:
        if self.nbytes + descriptors.nbytes <= self.max_bytes:
            key = image_digest(image)
            if key not in self._kept:
                self._kept[key] = descriptors
                self.nbytes += descriptors.nbytes

    def take(self, image: NDArray[Any]) -> NDArray[np.float32] | None:
        """The kept descriptors of `image` (forgotten now), or None."""
        if not self._kept:
            return None
        found = self._kept.pop(image_digest(image), None)
        if found is not None:
            self.nbytes -= found.nbytes
        return found

    def __len__(self) -> int:
        return len(self._kept)


def fit_vocabulary(descriptors: Iterable[NDArray[Any]], k: int = DEFAULT_CLUSTERS,
                   seed: int = 0,
                   max_descriptors: int = DEFAULT_MAX_VOCAB_DESCRIPTORS) -> NDArray[np.float32]:
    """K unit-norm centroids [k, D] from cosine k-means on a sample of per-image descriptors."""
    pool = l2_normalize(sample_descriptors(descriptors, max_descriptors, seed))
    if len(pool) < k:
        raise EncoderError(f"a {k}-word VLAD vocabulary needs at least {k} descriptors, "
                           f"got {len(pool)}; give more or larger images")
    kmeans = faiss.Kmeans(pool.shape[1], k, niter=KMEANS_ITERATIONS, seed=seed, spherical=True,
                          verbose=False, min_points_per_centroid=1,
                          max_points_per_centroid=len(pool) // k + 1)
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        kmeans.train(np.ascontiguousarray(pool))
    finally:
        faiss.omp_set_num_threads(threads)
    assert kmeans.centroids is not None, "faiss.Kmeans.train sets the centroids"
    return l2_normalize(kmeans.centroids)


def vlad(descriptors: NDArray[Any], centroids: NDArray[Any]) -> NDArray[np.float32]:
    """VLAD [K*D] of one image's L2-normalised descriptors [n, D]: hard assignment, residual
    sums, intra-normalisation, global L2. Empty clusters stay zero."""
    x = np.asarray(descriptors, dtype=np.float32)
    c = np.asarray(centroids, dtype=np.float32)
    k, d = c.shape
    if x.ndim != 2 or x.shape[1] != d:
        raise EncoderError(f"descriptors {x.shape} do not match a vocabulary of {k} x {d}")
    if len(x) == 0:
        return np.zeros(k * d, dtype=np.float32)
    onehot = np.zeros((len(x), k), dtype=np.float32)
    onehot[np.arange(len(x)), np.argmax(x @ c.T, axis=1)] = 1.0
    residuals = onehot.T @ x - onehot.sum(axis=0)[:, None] * c
    return l2_normalize(l2_normalize(residuals, axis=1).ravel())


@dataclass(frozen=True)
class PcaProjection:
    """A fitted (optionally whitened) PCA: `((x - mean) @ components.T) * scales`."""

    mean: NDArray[np.float32]
    components: NDArray[np.float32]
    scales: NDArray[np.float32]

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    def __call__(self, x: NDArray[Any]) -> NDArray[np.float32]:
        """The projection of each row, in float64 before it is rounded to float32: a float32
        product rounds a row by the batch it comes in (its place in BLAS's blocks), and a
        live map encodes its nodes in other batches than `epg build` (docs/design.md
        section 25); float64's differences are far below float32's step."""
        x = np.asarray(x, dtype=np.float32)
        rows = x.reshape(-1, x.shape[-1])
        out = np.empty((len(rows), self.dim), np.float32)
        for a in range(0, len(rows), PROJECTION_ROWS):
            part = rows[a:a + PROJECTION_ROWS].astype(np.float64) - self.mean
            out[a:a + len(part)] = (part @ self._components_t64) * self.scales
        return out.reshape(*x.shape[:-1], self.dim)

    @cached_property
    def _components_t64(self) -> NDArray[np.float64]:
        return self.components.T.astype(np.float64)


PROJECTION_ROWS = 4096
"""Rows `PcaProjection` converts to float64 at a time (bounds its memory)."""


WHITEN_EPS = 0.1
"""Whitening regularisation, relative to the largest variance (0.01 lost 1-8 points of R@1 on
7-Scenes against 0.1 in 14 of 16 effnet-vlad settings)."""


def fit_pca(x: NDArray[Any], dim: int, whiten: bool = True,
            eps: float = WHITEN_EPS) -> PcaProjection:
    """PCA of the rows of `x` [n, D] to `min(dim, n - 1, D)` components.

    Whitening divides each component by its standard deviation (regularised by `eps` times
    the largest variance, so near-degenerate directions are not blown up).
    """
    x = np.asarray(x, dtype=np.float32)
    n, D = x.shape
    d = min(int(dim), n - 1, D)
    if d < 1:
        raise EncoderError(f"a PCA needs at least 2 distinct samples, got {n}; "
                           "give more images (map nodes) or use pca_dim=0 (raw VLAD)")
    mean = x.mean(axis=0)
    xc = x - mean
    if n <= D:
        w, u = np.linalg.eigh((xc @ xc.T).astype(np.float64))
        order = np.argsort(w)[::-1][:d]
        w = np.maximum(w[order], 0.0)
        components = (u[:, order].T.astype(np.float32) @ xc)
        components = l2_normalize(components, axis=1)
    else:
        w, v = np.linalg.eigh((xc.T @ xc).astype(np.float64))
        order = np.argsort(w)[::-1][:d]
        w = np.maximum(w[order], 0.0)
        components = v[:, order].T.astype(np.float32)
    var = w / max(n - 1, 1)
    scales = 1.0 / np.sqrt(var + eps * max(float(var[0]), 1e-30)) if whiten else np.ones(d)
    return PcaProjection(mean.astype(np.float32), np.ascontiguousarray(components),
                         scales.astype(np.float32))


PCA_KEYS = ("pca_mean", "pca_components", "pca_scales")


def save_vocabulary(path: str | Path, centroids: NDArray[Any],
                    metadata: dict[str, Any] | None = None, pca: PcaProjection | None = None) -> None:
    """Write centroids [K, D] (and what made them, and optionally the PCA fitted with them) to a
    .safetensors file."""
    from safetensors.numpy import save

    from epg.io.atomic import write_bytes_atomic

    meta = {"format": VOCAB_FORMAT, "info": json.dumps(metadata or {}, sort_keys=True)}
    tensors = {"centroids": np.ascontiguousarray(centroids, dtype=np.float32)}
    if pca is not None:
        tensors |= {k: np.ascontiguousarray(v, dtype=np.float32)
                    for k, v in zip(PCA_KEYS, (pca.mean, pca.components, pca.scales))}
    write_bytes_atomic(path, save(tensors, metadata=meta))


def load_vocabulary_pca(path: str | Path) -> PcaProjection | None:
    """The PCA stored beside the centroids by `save_vocabulary`, if any."""
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        names = set(f.keys())
        if not all(k in names for k in PCA_KEYS):
            return None
        mean, components, scales = (f.get_tensor(k).astype(np.float32) for k in PCA_KEYS)
    return PcaProjection(mean, components, scales)


def load_vocabulary(path: str | Path) -> tuple[NDArray[np.float32], dict[str, Any]]:
    """Centroids [K, D] and metadata from a file written by `save_vocabulary`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise EncoderError("VLAD vocabulary file not found", path)
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            centroids = f.get_tensor("centroids")
    except Exception as exc:
        raise EncoderError(f"not a VLAD vocabulary file ({exc})", path) from None
    if meta.get("format") != VOCAB_FORMAT:
        raise EncoderError(f"not a VLAD vocabulary file (format {meta.get('format')!r})", path)
    return centroids.astype(np.float32), json.loads(meta.get("info", "{}"))


class VladPcaEncoder(Encoder):
    """Base of the localization encoders: subclasses provide `local_descriptors`.

    Map protocol: `fit_prior(images)` fits the vocabulary, `map_features` gives raw VLADs,
    `fit_map(vlads)` fits the PCA and returns the final embeddings. `pca_dim=0` keeps raw
    VLADs (the AnyLoc baseline). A vocabulary fitted elsewhere (a domain vocabulary) can be
    loaded with `load_vocabulary(path)` before building; it is then part of the map's state.
    """

    modality = "localization"

    def __init__(self, clusters: int = DEFAULT_CLUSTERS, pca_dim: int = DEFAULT_PCA_DIM,
                 whiten: bool = True, vocab_descriptors: int = DEFAULT_MAX_VOCAB_DESCRIPTORS,
                 seed: int = 0, batch_size: int = 8) -> None:
        if int(clusters) < 1 or int(pca_dim) < 0:
            raise EncoderError(f"need clusters >= 1 and pca_dim >= 0, got {clusters}, {pca_dim}")
        self.clusters = int(clusters)
        self.pca_dim = int(pca_dim)
        self.whiten = bool(whiten)
        self.vocab_descriptors = int(vocab_descriptors)
        self.seed = int(seed)
        self.batch_size = max(1, int(batch_size))
        self.centroids: NDArray[np.float32] | None = None
        self.pca: PcaProjection | None = None
        self._fit_memo: DescriptorMemo | None = None

    # --- what subclasses provide -----------------------------------------------------------
    @property
    @abstractmethod
    def descriptor_dim(self) -> int:
        """Length D of one local descriptor."""

    @abstractmethod
    def descriptor_config(self) -> dict[str, Any]:
        """Settings that define the local descriptors (a vocabulary is only valid for these)."""

    @abstractmethod
    def local_descriptors(self, images: Sequence[NDArray[np.uint8]]) -> list[NDArray[np.float32]]:
        """Per image, its L2-normalised local descriptors [n_i, D]."""

    # --- Encoder interface -----------------------------------------------------------------
    @property
    def vlad_dim(self) -> int:
        return self.clusters * self.descriptor_dim

    @property
    def dim(self) -> int:
        """K*D without PCA; with PCA `pca.dim` once fitted, else the requested `pca_dim`."""
        if self.pca_dim == 0:
            return self.vlad_dim
        return self.pca.dim if self.pca is not None else min(self.pca_dim, self.vlad_dim)

    def config(self) -> dict[str, Any]:
        return {**self.descriptor_config(), "clusters": self.clusters, "pca_dim": self.pca_dim,
                "whiten": self.whiten, "vocab_descriptors": self.vocab_descriptors,
                "seed": self.seed}

    @property
    def needs_prior_fit(self) -> bool:
        return self.centroids is None

    @property
    def is_fitted(self) -> bool:
        return self.centroids is not None and (self.pca_dim == 0 or self.pca is not None)

    def _descriptor_stream(self, images: Sequence[NDArray[np.uint8]]
                           ) -> Iterator[NDArray[np.float32]]:
        """Each image's local descriptors in order, computed in batches; those the last
        vocabulary fit kept (`DescriptorMemo`) are not computed again."""
        memo = self._fit_memo
        kept = [memo.take(im) if memo is not None else None for im in images]
        missing = [i for i, d in enumerate(kept) if d is None]
        computed: dict[int, NDArray[np.float32]] = {}
        done = 0
        for i, d in enumerate(kept):
            if d is None:
                if i not in computed:
                    batch = missing[done:done + self.batch_size]
                    computed = dict(zip(batch, self.local_descriptors([images[j] for j in batch]),
                                        strict=True))
                    done += len(batch)
                d = computed.pop(i)
            yield d

    def fit_prior(self, images: Sequence[NDArray[np.uint8]]) -> None:
        """Fit the vocabulary on (a sample of) the map's images; resets any fitted PCA. Their
        descriptors are kept (up to `FIT_MEMO_BYTES`) for the encoding pass that follows."""
        self._fit_memo = None
        memo = DescriptorMemo(FIT_MEMO_BYTES)

        def recorded() -> Iterator[NDArray[np.float32]]:
            for image, d in zip(images, self._descriptor_stream(images), strict=True):
                memo.keep(image, d)
                yield d

        self.centroids = fit_vocabulary(recorded(), self.clusters, self.seed, self.vocab_descriptors)
        self._fit_memo = memo
        self.pca = None

    def map_features(self, images: Sequence[NDArray[np.uint8]]) -> NDArray[np.float32]:
        """Raw VLADs [n, K*D]."""
        if self.centroids is None:
            raise EncoderError(f"encoder '{self.name}' has no VLAD vocabulary yet: fit one on "
                               "the map's images (fit_prior) or load one (load_vocabulary)")
        out = np.zeros((len(images), self.vlad_dim), dtype=np.float32)
        for row, d in enumerate(self._descriptor_stream(images)):
            out[row] = vlad(d, self.centroids)
        return out

    def fit_map(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Fit the PCA on the node VLADs (unless pca_dim=0, or a PCA came with a loaded
        vocabulary: maps built with one vocabulary file share it and can be merged); return the
        final embeddings."""
        self._fit_memo = None
        if getattr(self, "_pca_given", False) and self.pca is not None:
            return l2_normalize(self.pca(features))
        if self.pca_dim == 0:
            return l2_normalize(features)
        self.pca = fit_pca(features, self.pca_dim, self.whiten)
        return l2_normalize(self.pca(features))

    def project(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Final embeddings of raw VLADs (`map_features`) with the fitted PCA."""
        if self.pca_dim == 0:
            return l2_normalize(features)
        if self.pca is None:
            raise EncoderError(f"encoder '{self.name}' has no fitted PCA: build a map first "
                               "(fit_map), load one from a map, or use pca_dim=0")
        return l2_normalize(self.pca(features))

    def encode(self, images: Sequence[NDArray[np.uint8]]) -> NDArray[np.float32]:
        if not self.is_fitted:
            missing = "VLAD vocabulary" if self.centroids is None else "PCA"
            raise EncoderError(f"encoder '{self.name}' is not fitted (no {missing}): it is "
                               "fitted on a map's images; load it from a map or fit it first")
        return self.project(self.map_features(images))

    def state_dict(self) -> dict[str, NDArray[Any]]:
        state: dict[str, NDArray[Any]] = {}
        if self.centroids is not None:
            state["centroids"] = self.centroids
        if self.pca is not None:
            state.update(pca_mean=self.pca.mean, pca_components=self.pca.components,
                         pca_scales=self.pca.scales)
        return state

    def load_state_dict(self, state: dict[str, NDArray[Any]]) -> None:
        unknown = set(state) - {"centroids", "pca_mean", "pca_components", "pca_scales"}
        if unknown:
            raise EncoderError(f"encoder '{self.name}': unexpected state {sorted(unknown)}")
        self.centroids = None
        self.pca = None
        if "centroids" in state:
            self._set_centroids(np.asarray(state["centroids"], dtype=np.float32))
        if "pca_components" in state:
            pca = PcaProjection(np.asarray(state["pca_mean"], dtype=np.float32),
                                np.asarray(state["pca_components"], dtype=np.float32),
                                np.asarray(state["pca_scales"], dtype=np.float32))
            if pca.components.shape[1] != self.vlad_dim:
                raise EncoderError(f"encoder '{self.name}': saved PCA expects "
                                   f"{pca.components.shape[1]}-d VLADs, this one makes "
                                   f"{self.vlad_dim}-d")
            self.pca = pca

    def _set_centroids(self, centroids: NDArray[np.float32]) -> None:
        if centroids.shape != (self.clusters, self.descriptor_dim):
            raise EncoderError(f"encoder '{self.name}' needs a {self.clusters} x "
                               f"{self.descriptor_dim} vocabulary, got "
                               f"{' x '.join(map(str, centroids.shape))}")
        self.centroids = centroids

    # --- reusable (domain) vocabularies ----------------------------------------------------
    def save_vocabulary(self, path: str | Path) -> None:
        """Write the fitted vocabulary (and PCA, when fitted) with the descriptor settings it is
        valid for."""
        if self.centroids is None:
            raise EncoderError(f"encoder '{self.name}' has no vocabulary to save")
        save_vocabulary(path, self.centroids,
                        {"encoder": self.name, "descriptor": self.descriptor_config()}, self.pca)

    def load_vocabulary(self, path: str | Path) -> None:
        """Use a vocabulary from `save_vocabulary`; it must come from the same descriptors."""
        centroids, meta = load_vocabulary(path)
        want = json.loads(json.dumps({"encoder": self.name,
                                      "descriptor": self.descriptor_config()}))
        got = {"encoder": meta.get("encoder"), "descriptor": meta.get("descriptor")}
        if got != want:
            raise EncoderError(f"vocabulary was fitted for {json.dumps(got, sort_keys=True)}, "
                               f"not {json.dumps(want, sort_keys=True)}", path)
        self._set_centroids(centroids)
        self.pca = load_vocabulary_pca(path) if self.pca_dim else None
        if self.pca is not None and self.pca.components.shape[1] != self.vlad_dim:
            raise EncoderError(f"the vocabulary's PCA expects {self.pca.components.shape[1]}-d VLADs, "
                               f"this encoder makes {self.vlad_dim}-d", path)
        self._pca_given = self.pca is not None
