"""The Embedding Pose Graph in memory: a node table, edges, embeddings and their provenance."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, cast, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from epg.errors import MapFileError
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import GridConfig
from epg.geometry.poses import yaw_pitch
from epg.graph.codec import PQCodec
from epg.io.pages import gather_rows, release, scan_chunks

T = TypeVar("T")

EDGE_TRAVERSAL = 0
"""Consecutive stored nodes of one sequence: the camera really moved between them."""
EDGE_SPATIAL = 1
"""Nodes in adjacent position cells with close viewing directions."""
EDGE_KINDS = {EDGE_TRAVERSAL: "traversal", EDGE_SPATIAL: "spatial"}
PROFILE_KEY = "reloc_profile"
"""`build` key of the map's re-localization profile (`epg.tasks.profile`)."""
VERDICT_KEY = "verdict"
"""`build` key of the known/unknown thresholds (`epg.tasks.verdict`): they were calibrated on
this map's embeddings and nodes, so whatever changes those drops them (`uncalibrated_build`)."""
HELD_OUT_PREFIX = "heldout/"
"""`extras` keys of the build's held-out frames (`epg.mapping.heldout`), which calibrate the
map's known/unknown thresholds (`epg.tasks.verdict`)."""
HELD_OUT_EMBEDDING = HELD_OUT_PREFIX + "localization"
"""[H, d] float16 localization embeddings of the held-out frames."""
HELD_OUT_POSE = HELD_OUT_PREFIX + "pose"
"""[H, 4, 4] float64 their poses (T_world_cam)."""
HELD_OUT_BUNDLE = HELD_OUT_PREFIX + "bundle"
"""[H] int32 the held-out bundle (run of consecutive frames) of each."""
STORED_INDEX_PREFIX = "index/"
"""`extras` keys of search indexes stored with a map (`index/<modality>`, serialised FAISS)."""
ROUTE_PREFIX = "route/"
"""`extras` keys of the contracted route graph stored with a map (`epg.graph.routes`)."""


def path_affixes(paths: Sequence[str]) -> tuple[str, str]:
    """Longest prefix and suffix shared by all frame paths (stored once, not per node). The
    least and the greatest path decide the prefix (as in `os.path.commonprefix`), and the
    least and greatest reversed remainder the suffix, so two passes find them without a list
    of the paths: three lists of a 10 M-node map's paths as strings were 1.7 GB."""
    if not len(paths):
        return "", ""
    prefix = os.path.commonprefix(list(_least_and_greatest(paths)))
    tails = _least_and_greatest(p[len(prefix):][::-1] for p in paths)
    return prefix, os.path.commonprefix(list(tails))[::-1]


def _least_and_greatest(texts: Iterable[str]) -> tuple[str, str]:
    """min and max of non-empty `texts` in one pass."""
    items = iter(texts)
    least = greatest = next(items)
    for text in items:
        if text < least:
            least = text
        elif text > greatest:
            greatest = text
    return least, greatest


_ITER_BLOCK = 65536
"""Paths `FramePaths` decodes per read of its table when iterated."""


class FramePaths(Sequence[str]):
    """A loaded map's frame paths, decoded one at a time from the file's concatenated bytes:
    opening a million-node map does not build a million strings (0.5 s) before the first query,
    and the bytes and their ends may stay memory-mapped (no copy of a 10 M-node table)."""

    def __init__(self, raw: bytes | NDArray[np.uint8], ends: NDArray[np.integer[Any]],
                 prefix: str = "", suffix: str = "") -> None:
        self._raw, self._ends = raw, ends
        self._prefix, self._suffix = prefix, suffix

    def __len__(self) -> int:
        return int(self._ends.shape[0])

    def release(self) -> None:
        """Drop the process's mapping of the memory-mapped bytes and ends read so far (`epg.io.pages`)."""
        for array in (self._raw, self._ends):
            if isinstance(array, np.ndarray):
                release(array)

    def _one(self, i: int) -> str:
        start = int(self._ends[i - 1]) if i else 0
        text = bytes(self._raw[start:int(self._ends[i])]).decode("utf-8", "surrogateescape")
        return self._prefix + text + self._suffix

    @overload
    def __getitem__(self, index: int) -> str: ...

    @overload
    def __getitem__(self, index: slice) -> list[str]: ...

    def __getitem__(self, index: int | slice) -> str | list[str]:
        if isinstance(index, slice):
            return [self._one(i) for i in range(*index.indices(len(self)))]
        i = int(index) + (len(self) if index < 0 else 0)
        if not 0 <= i < len(self):
            raise IndexError(f"frame path {index} of {len(self)}")
        return self._one(i)

    def __iter__(self) -> Iterator[str]:
        """Every path in order, decoded from a block of the bytes at a time (slicing the mapped
        table once per path cost more than the decoding)."""
        for first in range(0, len(self), _ITER_BLOCK):
            ends = np.asarray(self._ends[first:first + _ITER_BLOCK], dtype=np.int64)
            base = int(self._ends[first - 1]) if first else 0
            block = bytes(self._raw[base:int(ends[-1])])
            start = 0
            for end in (ends - base).tolist():
                yield self._prefix + block[start:end].decode("utf-8", "surrogateescape") + self._suffix
                start = end

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Sequence) and len(other) == len(self) and all(
            a == b for a, b in zip(self, other))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"FramePaths({len(self)} paths)"

    def stored_bytes(self) -> int:
        """Bytes of the paths as the map file stores them (affixes once, an int32 end each),
        without decoding a path: `epg info` and GET /api/maps/NAME at 10 M nodes."""
        return len(self._raw) + 4 * len(self)


def first_non_finite_row(array: NDArray[Any], chunk_rows: int = 1 << 14) -> int | None:
    """Index of the first row holding NaN or inf (None if all finite); reads in chunks (a
    memory-mapped array's pages released after each: `epg.io.pages`), and tests float16 by its
    exponent bits (faster than np.isfinite)."""
    # enumerate, not a zip with a range: a zip that stops on the range skips the last release
    for i, chunk in enumerate(scan_chunks(array, chunk_rows)):
        start, block = i * chunk_rows, np.asarray(chunk)
        if block.dtype == np.float16:
            exponent = block.view(np.uint16) & np.uint16(0x7C00)
            if exponent.max(initial=0) < 0x7C00:
                continue
            bad = exponent == 0x7C00
        else:
            bad = ~np.isfinite(block)
        rows = np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1))
        if rows.size:
            return start + int(rows[0])
    return None


@dataclass(frozen=True)
class StoredPoses:
    """A map file's poses as it stores them, usually memory-mapped: rotations [N, 3, 3]
    float32 and positions [N, 3] float64. A loaded map answers queries and routes from these;
    the [N, 4, 4] float64 matrices (128 B a node: 1.28 GB at 10 M) are made on the first read of
    `EmbeddingPoseGraph.poses`."""

    rotation: NDArray[np.float32]
    position: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.position.shape[0])

    def __getitem__(self, nodes: NDArray[np.int64]) -> StoredPoses:
        """The poses of `nodes` (copies of their stored rows, no matrices made)."""
        return StoredPoses(np.asarray(self.rotation[nodes]), np.asarray(self.position[nodes]))

    def matrices(self) -> NDArray[np.float64]:
        """[N, 4, 4] T_world_cam."""
        poses = np.zeros((len(self), 4, 4))
        poses[:, :3, :3] = self.rotation
        poses[:, :3, 3] = self.position
        poses[:, 3, 3] = 1.0
        return poses


class _PoseMatrices:
    """`EmbeddingPoseGraph.poses`: set to [N, 4, 4] matrices or to `StoredPoses`, read as
    matrices (made from the stored arrays once, then kept, so in-place edits persist)."""

    def __get__(self, graph: EmbeddingPoseGraph | None, owner: type | None = None) -> Any:
        if graph is None:
            return self
        held = graph.__dict__["_poses"]
        if isinstance(held, StoredPoses):
            held = graph.__dict__["_poses"] = held.matrices()
        return held

    def __set__(self, graph: EmbeddingPoseGraph, value: NDArray[np.float64] | StoredPoses) -> None:
        graph.__dict__["_poses"] = value


@dataclass
class EmbeddingPoseGraph:
    """Nodes (visited poses, one per grid cell) with per-modality fp16 embeddings.

    Node arrays share the first dimension N. `sequence[n]` indexes `sequences`, whose entries
    describe the dataset each node came from (root, format, world offset, frame range), so
    `frame_paths[n]` (dataset-relative) finds the node's image again.
    """

    grid: GridConfig
    poses: NDArray[np.float64]
    """[N, 4, 4] T_world_cam (world offsets of the sequences applied); a loaded map is given
    `StoredPoses` and makes the matrices on first read (`positions`, `directions` and
    `rotations` read the stored arrays without them)."""
    keys: NDArray[np.int32]
    """[N, 5] grid keys (i, j, k, l, m)."""
    timestamps: NDArray[np.float64]
    """[N] seconds, in the node's own sequence."""
    frame_index: NDArray[np.int32]
    """[N] frame index in the node's sequence."""
    sequence: NDArray[np.int16]
    """[N] index into `sequences`."""
    scores: NDArray[np.float32]
    """[N] centering score of the node's frame in its cell."""
    frame_paths: Sequence[str]
    """[N] dataset-relative image paths (a `FramePaths` on a loaded map)."""
    embeddings: dict[str, NDArray[np.float16]] = field(default_factory=dict)
    """Modality (`semantic`, `localization`) -> [N, d] fp16, L2-normalised rows."""
    encoders: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Modality -> encoder description (name, modality, dim, config)."""
    encoder_state: dict[str, dict[str, NDArray[Any]]] = field(default_factory=dict)
    """Modality -> fitted arrays of the encoder (vocabulary, PCA)."""
    edges: NDArray[np.int32] = field(default_factory=lambda: np.zeros((0, 2), np.int32))
    """[E, 2] node index pairs (undirected, a < b)."""
    edge_kind: NDArray[np.uint8] = field(default_factory=lambda: np.zeros(0, np.uint8))
    edge_length: NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))
    """[E] metres travelled between the nodes (trajectory arc length or straight distance)."""
    sequences: list[dict[str, Any]] = field(default_factory=list)
    build: dict[str, Any] = field(default_factory=dict)
    """How the map was built: sampler settings and counts (frames seen, frames encoded...)."""
    extras: dict[str, NDArray[Any]] = field(default_factory=dict)
    """Optional arrays stored with the map, e.g. `scene_points` [M, 3] float32."""
    software: str = ""
    codes: dict[str, NDArray[np.uint8]] = field(default_factory=dict)
    """Modality -> [N, code_size] product-quantised embeddings (beside or instead of fp16)."""
    codecs: dict[str, PQCodec] = field(default_factory=dict)
    """Modality -> the codec of `codes[modality]` (trained on this map's embeddings)."""
    source: Any = field(default=None, init=False, repr=False, compare=False)
    """The file a loaded map came from (`epg.graph.storage.MapSource`), None in memory."""
    _finite_checked: set[str] = field(default_factory=set, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.validate()
        self._decoded: dict[str, NDArray[np.float16]] = {}
        self._derived: dict[str, tuple[tuple[object, ...], Any]] = {}

    def derived(self, name: str, make: Callable[[EmbeddingPoseGraph], T], *inputs: object) -> T:
        """`make(self)`, computed once and kept with the graph (a warm map answers many routes
        from one adjacency); made again when one of `inputs`, the arrays it is computed from
        (compared by identity), has been replaced since."""
        held = self._derived.get(name)
        if held is not None and len(held[0]) == len(inputs) and all(a is b for a, b in zip(held[0], inputs)):
            return held[1]
        value = make(self)
        self._derived[name] = (inputs, value)
        return value

    def __len__(self) -> int:
        return len(self.__dict__["_poses"])

    @property
    def num_nodes(self) -> int:
        return len(self)

    @property
    def pose_table(self) -> NDArray[np.float64] | StoredPoses:
        """What holds the poses (`StoredPoses`, or the matrices once made or given): what a
        cache of something made from every pose is keyed on."""
        held: NDArray[np.float64] | StoredPoses = self.__dict__["_poses"]
        return held

    @property
    def positions(self) -> NDArray[np.float64]:
        """[N, 3] camera centres (the stored array on a loaded map: read-only)."""
        held = self.__dict__["_poses"]
        return held.position if isinstance(held, StoredPoses) else held[:, :3, 3]

    @property
    def rotations(self) -> NDArray[np.floating[Any]]:
        """[N, 3, 3] R_world_cam (float32 as stored on a loaded map, else the matrices' float64)."""
        held = self.__dict__["_poses"]
        return held.rotation if isinstance(held, StoredPoses) else held[:, :3, :3]

    @property
    def directions(self) -> NDArray[np.float64]:
        """[N, 3] viewing directions (R[:, 2])."""
        return np.asarray(self.rotations[:, :, 2], dtype=np.float64)

    @property
    def modalities(self) -> list[str]:
        """Modalities with embeddings, stored as fp16, as codes, or both."""
        return sorted(set(self.embeddings) | set(self.codes))

    def embedding(self, modality: str) -> NDArray[np.float16]:
        """The [N, d] embeddings of `modality` (decoded from its codes when the map keeps no
        fp16); a clear error when the map has none. On first read they are compared with the
        file's checksum and tested for NaN and inf (both at once): a damaged map is one
        MapFileError, never an answer."""
        if modality not in self.embeddings and modality in self.codes:
            if modality not in self._decoded:
                self._decoded[modality] = self.codecs[modality].decode(
                    self.stored_codes(modality), np.float16)
            return self._decoded[modality]
        if modality not in self.embeddings:
            have = ", ".join(self.modalities) or "none"
            raise MapFileError(f"map has no {modality} embeddings (it has: {have}); "
                               f"rebuild it with --{modality} ENCODER")
        emb = self.embeddings[modality]
        if modality not in self._finite_checked:
            with ThreadPoolExecutor(max_workers=1) as pool:  # the CRC-32 (GIL released) beside the scan
                intact = pool.submit(self.checked, f"embedding/{modality}", emb)
                bad = first_non_finite_row(emb)
                intact.result()
            if bad is not None:
                where = f" ({self.source.path})" if self.source is not None else ""
                raise MapFileError(f"the map's {modality} embedding of node {bad} is not finite "
                                   f"(NaN or inf): the map is damaged{where}")
            self._finite_checked.add(modality)
        return emb

    def embedding_rows(self, modality: str, nodes: ArrayLike) -> NDArray[np.float32]:
        """The embeddings of `nodes` as float32: their fp16 rows, or on a map that keeps only
        codes those nodes' codes decoded (as `embedding` would give them, without decoding a
        10 M-node map whole)."""
        rows = np.asarray(nodes, dtype=np.int64)
        if modality not in self.embeddings and modality in self.codes and modality not in self._decoded:
            codes = gather_rows(self.stored_codes(modality), rows)
            return self.codecs[modality].decode(codes, np.float16).astype(np.float32)
        return np.asarray(self.embedding(modality)[rows], dtype=np.float32)

    def embedding_chunks(self, modality: str, rows: int) -> Iterator[NDArray[np.float16]]:
        """The [N, d] embeddings of `modality`, `rows` of them at a time in node order, as
        `embedding` gives them, without holding the map's whole: fp16 rows of a memory-mapped
        tensor have their pages released after each chunk (`scan_chunks`), and on a map keeping
        only codes each chunk's codes are decoded alone (`embedding_rows`'s decode, the same
        bytes as the whole decode's rows; nothing kept in the decode cache)."""
        if modality not in self.embeddings and modality in self.codes and modality not in self._decoded:
            codec = self.codecs[modality]
            for part in scan_chunks(self.stored_codes(modality), rows):
                yield codec.decode(part, np.float16)
            return
        yield from scan_chunks(self.embedding(modality), rows)

    def stored_codes(self, modality: str) -> NDArray[np.uint8]:
        """The [N, code_size] codes of `modality`, compared with the file's checksum on first use."""
        return self.checked(f"code/{modality}", self.codes[modality])

    def checked(self, name: str, array: NDArray[Any]) -> NDArray[Any]:
        """`array`, the map file's tensor `name`, compared with its stored checksum the first time
        it is read (a damaged map is one MapFileError, never an answer); as is in memory."""
        if self.source is not None:
            self.source.check(name, array)
        return array

    def image_path(self, node: int, data_root: str | Path | None = None) -> Path:
        """Where node `node`'s image lies: its sequence root (or `data_root`) / frame path."""
        root = data_root if data_root is not None else self.sequences[int(self.sequence[node])]["root"]
        return Path(root) / self.frame_paths[node]

    def intrinsics(self, node: int) -> Intrinsics:
        """Colour intrinsics of the camera that took node `node`."""
        return Intrinsics.from_dict(self.sequences[int(self.sequence[node])]["intrinsics"])

    def encoder_dim(self, modality: str) -> int | None:
        """The dimension the encoder record of `modality` gives (None without one)."""
        described = self.encoders.get(modality, {}).get("dim")
        return None if described is None else int(described)

    def validate(self) -> None:
        """Shapes and dtypes agree; raises MapFileError otherwise."""
        n = len(self)
        held = self.__dict__["_poses"]
        expect: dict[str, tuple[NDArray[Any], tuple[int, ...]]] = {
            "poses": (held.position, (n, 3)) if isinstance(held, StoredPoses) else (held, (n, 4, 4)),
            "rotations": (self.rotations, (n, 3, 3)),
            "keys": (self.keys, (n, 5)),
            "timestamps": (self.timestamps, (n,)),
            "frame_index": (self.frame_index, (n,)),
            "sequence": (self.sequence, (n,)),
            "scores": (self.scores, (n,)),
        }
        for name, (array, shape) in expect.items():
            if tuple(array.shape) != shape:
                raise MapFileError(f"node array '{name}' has shape {array.shape}, expected {shape}")
        if len(self.frame_paths) != n:
            raise MapFileError(f"{len(self.frame_paths)} frame paths for {n} nodes")
        for modality, emb in self.embeddings.items():
            if emb.ndim != 2 or emb.shape[0] != n:
                raise MapFileError(f"{modality} embeddings have shape {emb.shape}, expected ({n}, d)")
            if emb.dtype != np.float16:
                raise MapFileError(f"{modality} embeddings are {emb.dtype}, expected float16")
            if (described := self.encoder_dim(modality)) not in (None, emb.shape[1]):
                raise MapFileError(f"{modality} embeddings are {emb.shape[1]}-d but the encoder "
                                   f"'{self.encoders[modality].get('name')}' gives {described}-d")
        for modality, code in self.codes.items():
            codec = self.codecs.get(modality)
            if codec is None:
                raise MapFileError(f"{modality} codes have no codec")
            if code.dtype != np.uint8 or code.shape != (n, codec.code_size):
                raise MapFileError(f"{modality} codes are {code.dtype} {code.shape}, expected "
                                   f"uint8 ({n}, {codec.code_size})")
            if (described := self.encoder_dim(modality)) not in (None, codec.dim):
                raise MapFileError(f"{modality} codec is for {codec.dim}-d vectors but the encoder "
                                   f"'{self.encoders[modality].get('name')}' gives {described}-d")
        e = self.edges.shape[0]
        if self.edges.shape != (e, 2) or self.edge_kind.shape != (e,) or self.edge_length.shape != (e,):
            raise MapFileError("edge arrays disagree in length")
        if e and (self.edges.min() < 0 or self.edges.max() >= n):
            raise MapFileError("an edge points at a node that does not exist")
        if n and (self.sequence.min() < 0 or self.sequence.max() >= max(len(self.sequences), 1)):
            raise MapFileError("a node refers to a sequence the map does not describe")

    def node_table_bytes(self) -> int:
        """Bytes of the per-node arrays as stored: poses (float64 positions, float32 rotations),
        keys, times, frame refs, scores, embeddings."""
        arrays: list[NDArray[Any]] = [
            self.positions.astype(np.float64, copy=False), self.rotations.astype(np.float32, copy=False),
            self.keys, self.timestamps,
            self.frame_index, self.sequence, self.scores, *self.embeddings.values(), *self.codes.values()]
        if isinstance(self.frame_paths, FramePaths):
            return int(sum(a.nbytes for a in arrays) + self.frame_paths.stored_bytes())
        prefix, suffix = path_affixes(self.frame_paths)
        shared = len(os.fsencode(prefix)) + len(os.fsencode(suffix))
        paths = sum(len(os.fsencode(p)) - shared + 4 for p in self.frame_paths)
        return int(sum(a.nbytes for a in arrays) + paths)

    def edge_bytes(self) -> int:
        return int(self.edges.nbytes + self.edge_kind.nbytes + self.edge_length.nbytes)

    def model_state_bytes(self) -> int:
        return int(sum(a.nbytes for s in self.encoder_state.values() for a in s.values())
                   + sum(c.state_bytes for c in self.codecs.values()))

    def extras_bytes(self) -> int:
        return int(sum(a.nbytes for a in self.extras.values()))

    def uncalibrated_build(self) -> dict[str, Any]:
        """`build` without what was calibrated on the embeddings and nodes (the verdict): for a
        map whose embeddings or node set change (compress, subset; merge builds its own)."""
        return {k: v for k, v in self.build.items() if k != VERDICT_KEY}

    def subset(self, nodes: NDArray[np.int64]) -> EmbeddingPoseGraph:
        """A map of the given nodes only (edges between kept nodes survive, renumbered; stored
        search indexes and the route graph, made for the full node table, are dropped)."""
        nodes = np.asarray(nodes, dtype=np.int64)
        remap = np.full(len(self), -1, dtype=np.int64)
        remap[nodes] = np.arange(nodes.size)
        keep = (remap[self.edges[:, 0]] >= 0) & (remap[self.edges[:, 1]] >= 0) if len(
            self.edges) else np.zeros(0, bool)
        return EmbeddingPoseGraph(
            grid=self.grid, poses=cast(NDArray[np.float64], self.pose_table[nodes]), keys=self.keys[nodes],
            timestamps=self.timestamps[nodes], frame_index=self.frame_index[nodes],
            sequence=self.sequence[nodes], scores=self.scores[nodes],
            frame_paths=[self.frame_paths[i] for i in nodes.tolist()],
            embeddings={m: e[nodes] for m, e in self.embeddings.items()},
            encoders=self.encoders, encoder_state=self.encoder_state,
            edges=remap[self.edges[keep]].astype(np.int32), edge_kind=self.edge_kind[keep],
            edge_length=self.edge_length[keep], sequences=self.sequences, build=self.uncalibrated_build(),
            extras={k: v for k, v in self.extras.items()
                    if not k.startswith((STORED_INDEX_PREFIX, ROUTE_PREFIX))},
            software=self.software,
            codes={m: c[nodes] for m, c in self.codes.items()}, codecs=self.codecs)

    def node_poses(self, nodes: ArrayLike) -> StoredPoses:
        """The rotations and positions of `nodes`, read without keeping a loaded map's pages
        (`gather_rows`)."""
        ids = np.asarray(nodes, dtype=np.int64).reshape(-1)
        return StoredPoses(gather_rows(self.rotations, ids), gather_rows(self.positions, ids))

    def node_list(self, nodes: ArrayLike | None = None, poses: StoredPoses | None = None
                  ) -> list[dict[str, Any]]:
        """Every node (or `nodes`, in their order, read without keeping a loaded map's pages:
        `gather_rows`; `poses`: their `node_poses`, when the caller has them) as `epg info
        --nodes` prints it: id, position, yaw and pitch (degrees, about the map's up),
        timestamp, sequence name and frame (a path, or `TOPIC@STAMP` for bags)."""
        if nodes is None:
            ids = np.arange(len(self))
            positions, rotations, stamps, sequence = self.positions, self.rotations, self.timestamps, \
                self.sequence
        else:
            ids = np.asarray(nodes, dtype=np.int64).reshape(-1)
            poses = poses if poses is not None else self.node_poses(ids)
            positions, rotations = poses.position, poses.rotation
            stamps, sequence = gather_rows(self.timestamps, ids), gather_rows(self.sequence, ids)
        directions = np.asarray(rotations[:, :, 2], np.float64)
        yaw, pitch = yaw_pitch(directions, self.grid.up) if len(ids) else (np.zeros(0), np.zeros(0))
        names = [s.get("name") or s.get("format") or str(i) for i, s in enumerate(self.sequences)]
        listed = [{"node": n, "position": [round(float(v), 4) for v in positions[i]],
                   "yaw_deg": round(float(np.degrees(yaw[i])), 2),
                   "pitch_deg": round(float(np.degrees(pitch[i])), 2),
                   "timestamp": float(stamps[i]),
                   "sequence": names[int(sequence[i])] if names else int(sequence[i]),
                   "frame": self.frame_paths[n]} for i, n in enumerate(ids.tolist())]
        if nodes is not None and isinstance(self.frame_paths, FramePaths):
            self.frame_paths.release()
        return listed

    def summary(self) -> dict[str, Any]:
        """What `epg info --json` prints."""
        stats = self.build.get("stats", {})
        seen = int(stats.get("frames_seen", 0))
        encoded = int(stats.get("frames_encoded", 0))
        kinds, counts = np.unique(self.edge_kind, return_counts=True)
        return {
            "nodes": len(self),
            "frames_seen": seen,
            "frames_encoded": encoded,
            "encoded_fraction": encoded / seen if seen else 0.0,
            "node_table_bytes": self.node_table_bytes(),
            "edge_bytes": self.edge_bytes(),
            "model_state_bytes": self.model_state_bytes(),
            "extras_bytes": self.extras_bytes(),
            "edges": {EDGE_KINDS.get(int(k), str(k)): int(c) for k, c in zip(kinds, counts)},
            "grid": {"dl": self.grid.dl, "dtheta_deg": self.grid.dtheta_deg,
                     "dphi_deg": self.grid.dphi_deg, "up": list(self.grid.up)},
            "encoders": {m: {"name": d["name"], "dim": d["dim"], "config": d.get("config", {})}
                         for m, d in self.encoders.items()},
            "sequences": [{"name": s.get("name"), "format": s.get("format"), "root": s.get("root"),
                           "offset": s.get("offset"), "frames": s.get("frames"),
                           "time_span_s": s.get("time_span_s")}
                          for s in self.sequences],
            "build": {k: v for k, v in self.build.items() if k != "stats"} | {"stats": stats},
            "extras": {k: list(v.shape) for k, v in self.extras.items()},
            "codecs": {m: c.record() | {"fp16_kept": m in self.embeddings}
                       for m, c in self.codecs.items()},
            "software": self.software,
        }


EmbeddingPoseGraph.poses = _PoseMatrices()  # type: ignore[assignment]
