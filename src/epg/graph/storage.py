"""The `.epg` map file: one safetensors file (no pickle), memory-mapped on load.

Layout: safetensors tensors plus a JSON document in the header metadata under the key `epg`.

- `node/position` float64 [N, 3] and `node/rotation` float32 [N, 3, 3] (T_world_cam; formats 1
  and 2 stored `node/pose` float64 [N, 3, 4]), `node/key` int32 [N, 5], `node/timestamp` float64 [N],
  `node/frame` int32 [N], `node/sequence` int16 [N], `node/score` float32 [N],
  `node/path_bytes` uint8 [B] + `node/path_end` int32 [N] (UTF-8 frame paths, concatenated)
- `embedding/<modality>` float16 [N, d]
- `edge/index` int32 [E, 2], `edge/kind` uint8 [E], `edge/length` float32 [E]
- `code/<modality>` uint8 [N, code_size]: product-quantised embeddings (`epg.graph.codec`),
  beside or instead of `embedding/<modality>`; `codec/<modality>/<name>`: the codec's arrays
- `state/<modality>/<name>`: fitted encoder arrays; `extra/<name>`: optional arrays
- metadata `epg`: format name and version, software version, grid, encoders, codecs (one
  record per coded modality, checked on load), sequences, build, and (format 2) `checksums`:
  the CRC-32 of every tensor's bytes.
- metadata `epg_header_crc32` (format 4): the CRC-32 of the file's first bytes up to the end of
  the header (the size field, the tensor table and all metadata, this value read as
  `00000000`), so a flipped byte anywhere in the header is caught even where it leaves valid
  JSON (a grid size, a focal length, a dataset root, an encoder setting).

Format 3 stores rotations as float32 (about 1e-7 rad, far below any pose estimate's error)
and positions as float64 (exact at any scale: metres in UTM coordinates stay exact), which
takes a node's pose from 96 to 60 bytes; a million-node map saves 36 MB.

Loading validates the header as a schema before using it (`validate_header`: types, dtypes,
shapes and offsets consistent with the file size, list lengths, bounded nesting) and refuses
non-finite poses. No command answers from a tensor that fails its checksum: the node table,
the edges, the encoder state, the codecs and the extras are compared on load
(`LOAD_CHECKED_PREFIXES`); embeddings and codes on their first read, with the test for NaN and
infinities (`EmbeddingPoseGraph.embedding`: about 1.5 s per 768-d modality at a million nodes,
paid by the first query of that modality, not by opening the map); a stored search index when
deserialised. `verify_map` (`epg verify`) compares all of them.
The header checksum is compared on every read of the header (`read_header`), before the
schema. Format 1 files (no checksums), format 2 files (float64 poses) and format 3 files (no
header checksum) still load.

Writes go to a hidden temporary file beside the target, then `os.replace`, so a crash or an
interrupt never leaves a partial map under the target name. The file contains no wall-clock
time, so building the same data twice gives identical bytes.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import stat
import struct
import zlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

import epg
from epg.errors import MapFileError
from epg.geometry.camera import Intrinsics
from epg.geometry.grid import GridConfig
from epg.graph.codec import PQCodec
from epg.graph.epg import EmbeddingPoseGraph, FramePaths, StoredPoses, first_non_finite_row, path_affixes
from epg.io.atomic import atomic_output
from epg.io.pages import scan_chunks

FORMAT_NAME = "epg"
FORMAT_VERSION = 4
READABLE_VERSIONS = (1, 2, 3, 4)
"""Format 1 is format 2 without checksums; format 3 splits format 2's float64 `node/pose` into
float64 positions and float32 rotations; format 4 is format 3 with a header checksum."""
CHECKSUM_ALGORITHM = "crc32"
HEADER_CHECKSUM_KEY = "epg_header_crc32"
"""Key of the header checksum in the safetensors metadata (format 4)."""
HEADER_CHECKSUM_VERSION = 4
_CHECKSUM_PLACEHOLDER = "00000000"
LOAD_CHECKED_PREFIXES = ("node/", "edge/", "state/", "codec/", "extra/")
"""Tensors whose checksum is compared on every load (small: ~150 bytes per node, plus the
extras: held-out frames, scene points). Embeddings and codes are compared on their first read
(`EmbeddingPoseGraph.checked`), stored search indexes when deserialised, stored thumbnails on
the first one shown (`epg.graph.views`)."""
LAZILY_CHECKED_PREFIXES = ("embedding/", "code/", "extra/index/", "extra/route/", "extra/thumbnails/jpeg")
MAX_HEADER_BYTES = 256 << 20
MAX_JSON_DEPTH = 64
MAX_TENSOR_RANK = 8
_CHUNK = 16 << 20
_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64,
           "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "U16": np.uint16,
           "U32": np.uint32, "U64": np.uint64, "BOOL": np.bool_}
_POSE_DTYPES = {"node/position": np.float64, "node/rotation": np.float32}
_OLD_POSE_DTYPES = {"node/pose": np.float64}
"""Formats 1 and 2: [N, 3, 4] float64."""
_NODE_DTYPES = {"node/key": np.int32, "node/timestamp": np.float64,
                "node/frame": np.int32, "node/sequence": np.int16, "node/score": np.float32,
                "node/path_bytes": np.uint8, "node/path_end": np.int32, "edge/index": np.int32,
                "edge/kind": np.uint8, "edge/length": np.float32}


@dataclass(frozen=True)
class ChunkedRows:
    """An [rows, dim] tensor that `save_map` writes chunk by chunk as `make` gives it and never
    holds whole (`save_map(..., streamed=...)`): a map whose fp16 embeddings do not fit in
    memory (10 M nodes of 768 + 512 dimensions are 25.6 GB) is written without a temporary
    copy. `make(i)` gives rows [i * chunk_rows, (i + 1) * chunk_rows) (fewer for the last)."""

    rows: int
    dim: int
    chunk_rows: int
    make: Callable[[int], NDArray[Any]]
    dtype: np.dtype[Any] = field(default_factory=lambda: np.dtype(np.float16))

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.dim

    @property
    def nbytes(self) -> int:
        return self.rows * self.dim * self.dtype.itemsize

    def chunks(self) -> Iterator[NDArray[Any]]:
        """Each chunk, checked for its shape and converted to `dtype` (C order)."""
        for i, start in enumerate(range(0, self.rows, self.chunk_rows)):
            part = np.ascontiguousarray(self.make(i), dtype=self.dtype)
            want = (min(self.chunk_rows, self.rows - start), self.dim)
            if part.shape != want:
                raise MapFileError(f"chunk {i} of a streamed tensor has shape {part.shape}, expected {want}")
            yield part


Tensor = NDArray[Any] | ChunkedRows
"""What `save_file` writes: an array, or rows made chunk by chunk."""


def _tensors(graph: EmbeddingPoseGraph, affixes: tuple[str, str]) -> dict[str, NDArray[Any]]:
    prefix, suffix = affixes
    paths = [os.fsencode(p[len(prefix):len(p) - len(suffix)]) for p in graph.frame_paths]
    ends = np.cumsum([len(p) for p in paths], dtype=np.int64)
    if ends.size and ends[-1] > np.iinfo(np.int32).max:
        raise MapFileError("frame paths exceed 2 GiB")
    tensors: dict[str, NDArray[Any]] = {
        "node/position": np.ascontiguousarray(graph.positions, dtype=np.float64),
        "node/rotation": np.ascontiguousarray(graph.rotations, dtype=np.float32),
        "node/key": np.ascontiguousarray(graph.keys, dtype=np.int32),
        "node/timestamp": np.ascontiguousarray(graph.timestamps, dtype=np.float64),
        "node/frame": np.ascontiguousarray(graph.frame_index, dtype=np.int32),
        "node/sequence": np.ascontiguousarray(graph.sequence, dtype=np.int16),
        "node/score": np.ascontiguousarray(graph.scores, dtype=np.float32),
        "node/path_bytes": np.frombuffer(b"".join(paths), dtype=np.uint8).copy(),
        "node/path_end": ends.astype(np.int32),
        "edge/index": np.ascontiguousarray(graph.edges, dtype=np.int32).reshape(-1, 2),
        "edge/kind": np.ascontiguousarray(graph.edge_kind, dtype=np.uint8),
        "edge/length": np.ascontiguousarray(graph.edge_length, dtype=np.float32),
    }
    for modality, emb in graph.embeddings.items():
        tensors[f"embedding/{modality}"] = np.ascontiguousarray(emb, dtype=np.float16)
    for modality, codes in graph.codes.items():
        tensors[f"code/{modality}"] = np.ascontiguousarray(codes, dtype=np.uint8)
        for name, array in graph.codecs[modality].state().items():
            tensors[f"codec/{modality}/{name}"] = array
    for modality, state in graph.encoder_state.items():
        for name, array in state.items():
            tensors[f"state/{modality}/{name}"] = np.ascontiguousarray(array)
    for name, array in graph.extras.items():
        tensors[f"extra/{name}"] = np.ascontiguousarray(array)
    return tensors


_DTYPE_CODES = {np.dtype(v): k for k, v in _DTYPES.items()}


def _checksum_span(header: bytes) -> tuple[int, int] | None:
    """Byte range of the header checksum's 8 hex digits in the raw header (None when absent or
    not exactly once)."""
    marker = f'"{HEADER_CHECKSUM_KEY}":"'.encode()
    first = header.find(marker)
    if first < 0 or header.find(marker, first + 1) >= 0:
        return None
    start = first + len(marker)
    return start, start + len(_CHECKSUM_PLACEHOLDER)


def _header_crc(size_field: bytes, header: bytes, span: tuple[int, int]) -> str:
    blanked = header[:span[0]] + _CHECKSUM_PLACEHOLDER.encode() + header[span[1]:]
    return f"{zlib.crc32(blanked, zlib.crc32(size_field)):08x}"


def encode_header(table: dict[str, Any], header_checksum: bool = False) -> bytes:
    """The size field and the JSON header (padded to 8 bytes) of a safetensors file whose tensor
    table and `__metadata__` are `table`; with `header_checksum`, the metadata also holds the
    CRC-32 of these bytes (`HEADER_CHECKSUM_KEY`)."""
    table = dict(table)
    if header_checksum:
        table["__metadata__"] = {**table.get("__metadata__", {}),
                                 HEADER_CHECKSUM_KEY: _CHECKSUM_PLACEHOLDER}
    header = json.dumps(table, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)
    size_field = struct.pack("<Q", len(header))
    if header_checksum:
        span = _checksum_span(header)
        if span is None:
            raise MapFileError(f"the metadata may not contain the text '{HEADER_CHECKSUM_KEY}'")
        header = header[:span[0]] + _header_crc(size_field, header, span).encode() + header[span[1]:]
    return size_field + header


def _table(tensors: dict[str, Tensor], metadata: dict[str, str] | None) -> tuple[list[str], dict[str, Any]]:
    """The write order (widest dtype first) and the safetensors tensor table of `tensors`."""
    order = sorted(tensors, key=lambda name: (-tensors[name].dtype.itemsize, name))
    table: dict[str, Any] = {}
    offset = 0
    for name in order:
        array = tensors[name]
        table[name] = {"dtype": _DTYPE_CODES[np.dtype(array.dtype)], "shape": list(array.shape),
                       "data_offsets": [offset, offset + array.nbytes]}
        offset += array.nbytes
    if metadata:
        table["__metadata__"] = metadata
    return order, table


def save_file(tensors: dict[str, Tensor], filename: str | Path,
              metadata: dict[str, str] | None = None, header_checksum: bool = False) -> dict[str, str]:
    """Write `tensors` in the safetensors format, streaming each array to `filename`; with
    `header_checksum`, the header carries its own CRC-32 (format 4 maps). Arrays are written
    in chunks, a memory-mapped one's pages released after each (`epg.io.pages`), and
    `ChunkedRows` as they are made; returns the CRC-32 of each `ChunkedRows`'s bytes (their
    checksums can only be known once written: `rewrite_header`).

    Written here rather than by `safetensors.numpy.save_file`, which stages the file in its own
    `.tmpXXXXXX` beside the target (left behind, unrecognisable, when the process is killed)
    and creates it with mode 0600; the bytes are what the safetensors library reads."""
    order, table = _table(tensors, metadata)
    made: dict[str, str] = {}
    with open(filename, "wb") as f:
        f.write(encode_header(table, header_checksum))
        for name in order:
            tensor = tensors[name]
            if isinstance(tensor, ChunkedRows):
                crc = 0
                for part in tensor.chunks():
                    raw: Any = part.reshape(-1).view(np.uint8)
                    crc = zlib.crc32(memoryview(raw), crc)
                    f.write(memoryview(raw))
                made[name] = f"{crc:08x}"
                continue
            data: Any = np.ascontiguousarray(tensor).reshape(-1).view(np.uint8)
            chunk: Any
            for chunk in scan_chunks(data, _CHUNK):
                f.write(memoryview(chunk))
    return made


def rewrite_header(tensors: dict[str, Tensor], filename: str | Path, metadata: dict[str, str],
                   header_checksum: bool = False) -> None:
    """Write the header of a file `save_file` wrote with the same `tensors` again, with new
    `metadata` of the same length (the checksums of streamed tensors in place of placeholders
    of as many digits), so the data offsets stay."""
    _, table = _table(tensors, metadata)
    header = encode_header(table, header_checksum)
    with open(filename, "r+b") as f:
        (size,) = struct.unpack("<Q", f.read(8))
        if size + 8 != len(header):
            raise MapFileError("the header changed length when its checksums were filled in", filename)
        f.seek(0)
        f.write(header)


def tensor_checksum(array: NDArray[Any]) -> str:
    """CRC-32 of an array's bytes (C order), as 8 hex digits; read in 16 MB chunks, a
    memory-mapped tensor's pages released after each (`epg.io.pages`)."""
    flat = np.ascontiguousarray(array).reshape(-1).view(np.uint8)
    crc = 0
    chunk: Any
    for chunk in scan_chunks(flat, _CHUNK):
        crc = zlib.crc32(memoryview(chunk), crc)
    return f"{crc:08x}"


def _metadata(graph: EmbeddingPoseGraph, affixes: tuple[str, str],
              tensors: dict[str, Tensor], streamed: dict[str, str] | None = None) -> dict[str, Any]:
    """The `epg` metadata of a map; `streamed`: the checksums of its `ChunkedRows` tensors
    (placeholders before they are written)."""
    sums = {name: tensor_checksum(a) for name, a in tensors.items() if not isinstance(a, ChunkedRows)}
    sums |= streamed or {}
    return {
        "checksums": {"algorithm": CHECKSUM_ALGORITHM, "tensors": dict(sorted(sums.items()))},
        "frame_path_affixes": list(affixes),
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "software": f"epg {epg.__version__}",
        "nodes": len(graph),
        "grid": graph.grid.to_dict(),
        "encoders": graph.encoders,
        "codecs": {m: c.record() for m, c in graph.codecs.items()},
        "sequences": graph.sequences,
        "build": graph.build,
    }


def save_map(graph: EmbeddingPoseGraph, path: str | Path, streamed: Mapping[str, ChunkedRows] | None = None
             ) -> Path:
    """Write `graph` to `path` atomically; returns the path. `streamed`: fp16 embeddings by
    modality that the graph does not hold, written as `embedding/<modality>` chunk by chunk
    (`ChunkedRows`; their checksums are filled into the header once written)."""
    graph.validate()
    path = Path(path)
    if not path.parent.is_dir():
        raise MapFileError(f"folder '{path.parent}' does not exist", path)
    affixes = path_affixes(graph.frame_paths)
    tensors: dict[str, Tensor] = dict(_tensors(graph, affixes))
    for modality, rows in (streamed or {}).items():
        _check_streamed(graph, modality, rows)
        tensors[f"embedding/{modality}"] = rows
    blank = {name: _CHECKSUM_PLACEHOLDER for name, a in tensors.items() if isinstance(a, ChunkedRows)}

    def metadata(sums: dict[str, str]) -> dict[str, str]:
        meta = _metadata(graph, affixes, tensors, sums)
        return {FORMAT_NAME: json.dumps(meta, sort_keys=True, separators=(",", ":"))}

    with atomic_output(path) as tmp:
        made = save_file(tensors, str(tmp), metadata=metadata(blank), header_checksum=True)
        if made:
            rewrite_header(tensors, str(tmp), metadata(made), header_checksum=True)
    return path


def _check_streamed(graph: EmbeddingPoseGraph, modality: str, rows: ChunkedRows) -> None:
    """Streamed embeddings must be fp16 rows of every node, of the encoder's dimension, of a
    modality the graph does not already hold."""
    if modality in graph.embeddings:
        raise MapFileError(f"{modality} embeddings are both held and streamed")
    if rows.dtype != np.float16 or rows.rows != len(graph) or rows.chunk_rows < 1:
        raise MapFileError(f"streamed {modality} embeddings are {rows.dtype} [{rows.rows}, {rows.dim}] "
                           f"in chunks of {rows.chunk_rows}, expected float16 rows of {len(graph)} nodes")
    if (described := graph.encoder_dim(modality)) not in (None, rows.dim):
        raise MapFileError(f"streamed {modality} embeddings are {rows.dim}-d but the encoder gives "
                           f"{described}-d")


def is_map_file(path: str | Path) -> bool:
    """Whether `path` is a readable epg map (an earlier output that may be replaced)."""
    try:
        read_header(path)
    except MapFileError:
        return False
    return True


def _json_depth(value: Any, limit: int) -> int:
    """Nesting depth of a parsed JSON value (stops counting past `limit`)."""
    depth, level = 0, [value]
    while level and depth <= limit:
        depth += 1
        level = [v for item in level if isinstance(item, (dict, list))
                 for v in (item.values() if isinstance(item, dict) else item)]
    return depth


def _parse_json(text: Any, what: str, path: Path) -> Any:
    if not isinstance(text, (str, bytes)):
        raise MapFileError(f"not an epg map ({what} is not text)", path)
    try:
        value = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise MapFileError(f"not an epg map (unreadable {what})", path) from None
    if _json_depth(value, MAX_JSON_DEPTH) > MAX_JSON_DEPTH:
        raise MapFileError(f"{what} is nested more than {MAX_JSON_DEPTH} levels deep", path)
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _require(ok: bool, message: str, path: Path) -> None:
    if not ok:
        raise MapFileError(message, path)


def validate_tensor_table(header: dict[str, Any], data_size: int, path: Path) -> None:
    """Every tensor entry: a known dtype, a shape of non-negative ints, offsets inside the data
    and matching the shape, no two tensors sharing bytes. Raises MapFileError."""
    spans = []
    for name, info in header.items():
        _require(isinstance(info, dict), f"tensor '{name}' has no description", path)
        dtype, shape, offsets = info.get("dtype"), info.get("shape"), info.get("data_offsets")
        _require(isinstance(dtype, str) and dtype in _DTYPES, f"tensor '{name}' has an unknown dtype "
                 f"{str(dtype)[:20]!r}", path)
        _require(isinstance(shape, list) and len(shape) <= MAX_TENSOR_RANK
                 and all(_is_int(v) and v >= 0 for v in shape),
                 f"tensor '{name}' has a malformed shape", path)
        _require(isinstance(offsets, list) and len(offsets) == 2 and all(_is_int(v) for v in offsets)
                 and 0 <= offsets[0] <= offsets[1], f"tensor '{name}' has malformed offsets", path)
        nbytes = math.prod(shape) * np.dtype(_DTYPES[dtype]).itemsize
        _require(offsets[1] <= data_size and offsets[1] - offsets[0] == nbytes,
                 f"tensor '{name}' is corrupt or truncated (its shape and offsets do not fit the "
                 f"file's {data_size} data bytes)", path)
        spans.append((offsets[0], offsets[1], name))
    spans.sort()
    for (_, end, a), (begin, _, b) in itertools.pairwise(spans):
        _require(begin >= end, f"tensors '{a}' and '{b}' overlap", path)


def validate_metadata(meta: Any, names: set[str], path: Path) -> None:
    """The epg metadata document: types and lengths of every field load_map uses."""
    _require(isinstance(meta, dict) and meta.get("format") == FORMAT_NAME, "not an epg map", path)
    version = meta.get("format_version")
    if not _is_int(version) or version not in READABLE_VERSIONS:
        shown = repr(version)[:40]
        kind = "" if _is_int(version) else f" (a {type(version).__name__}, not a number)"
        raise MapFileError(
            f"map format version {shown}{kind}, written by {str(meta.get('software'))[:40]!r}, is not "
            f"one this epg {epg.__version__} reads (versions {', '.join(map(str, READABLE_VERSIONS))}); "
            "rebuild the map", path)
    _require(_is_int(meta.get("nodes")) and 0 <= meta["nodes"] < 1 << 40, "'nodes' must be a count", path)
    grid = meta.get("grid")
    _require(isinstance(grid, dict) and all(_is_number(grid.get(k)) for k in ("dl", "dtheta_deg", "dphi_deg"))
             and isinstance(grid.get("up"), list) and len(grid["up"]) == 3
             and all(_is_number(v) for v in grid["up"]), "'grid' is malformed", path)
    try:
        GridConfig.from_dict(grid)
    except ValueError as exc:
        raise MapFileError(f"'grid' is invalid ({exc})", path) from None
    encoders = meta.get("encoders", {})
    _require(isinstance(encoders, dict), "'encoders' must be an object", path)
    for modality, enc in encoders.items():
        _require(isinstance(enc, dict) and isinstance(enc.get("name"), str)
                 and (enc.get("dim") is None or (_is_int(enc["dim"]) and enc["dim"] > 0))
                 and isinstance(enc.get("config", {}), dict),
                 f"encoder '{modality}' is malformed", path)
    sequences = meta.get("sequences", [])
    _require(isinstance(sequences, list), "'sequences' must be a list", path)
    for i, seq in enumerate(sequences):
        _require(isinstance(seq, dict) and isinstance(seq.get("root", ""), str),
                 f"sequence {i} is malformed", path)
        if "intrinsics" in seq:
            intr = seq["intrinsics"]
            _require(isinstance(intr, dict) and all(_is_number(intr.get(k)) for k in
                                                    ("fx", "fy", "cx", "cy", "width", "height")),
                     f"sequence {i} has malformed intrinsics", path)
            try:
                Intrinsics.from_dict(intr)
            except ValueError as exc:
                raise MapFileError(f"sequence {i} has invalid intrinsics ({exc})", path) from None
    build = meta.get("build", {})
    _require(isinstance(build, dict) and isinstance(build.get("stats", {}), dict),
             "'build' must be an object with 'stats' an object", path)
    _require(all(_is_int(build.get("stats", {}).get(k, 0)) for k in ("frames_seen", "frames_encoded")),
             "'build.stats' frame counts must be integers", path)
    _require(isinstance(meta.get("software", ""), str), "'software' must be text", path)
    affixes = meta.get("frame_path_affixes", ["", ""])
    _require(isinstance(affixes, list) and len(affixes) == 2 and all(isinstance(a, str) for a in affixes),
             "'frame_path_affixes' must be two strings", path)
    if version >= 2:
        sums = meta.get("checksums")
        _require(isinstance(sums, dict) and sums.get("algorithm") == CHECKSUM_ALGORITHM
                 and isinstance(sums.get("tensors"), dict), "'checksums' is missing or malformed", path)
        table = sums["tensors"]
        _require(set(table) == names and all(isinstance(v, str) and len(v) == 8 for v in table.values()),
                 "'checksums' does not list every tensor", path)


def _file_size(path: Path) -> int:
    """Size of a map file; a missing path, a folder, a special file or a symlink loop is one
    clear MapFileError."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise MapFileError("no such map file", path) from None
    except OSError as exc:
        raise MapFileError(f"cannot open the map ({exc.strerror or exc})", path) from None
    if stat.S_ISDIR(st.st_mode):
        raise MapFileError("is a folder, not a map file", path)
    if not stat.S_ISREG(st.st_mode):
        raise MapFileError("is not a regular file", path)
    return int(st.st_size)


def read_header(path: str | Path) -> tuple[dict[str, Any], dict[str, Any], int]:
    """(tensor table, epg metadata, byte offset of the data) of a map file, without its data."""
    path = Path(path)
    file_size = _file_size(path)
    try:
        with open(path, "rb") as f:
            size_bytes = f.read(8)
            if len(size_bytes) != 8:
                raise MapFileError("not an epg map (file too short)", path)
            (header_size,) = struct.unpack("<Q", size_bytes)
            if header_size > min(file_size - 8, MAX_HEADER_BYTES):
                raise MapFileError("not an epg map (bad header size)", path)
            text = f.read(header_size)
    except OSError as exc:
        raise MapFileError(f"cannot read the map ({exc.strerror or exc})", path) from None
    header = _parse_json(text, "header", path)
    _require(isinstance(header, dict), "not an epg map (the header is not an object)", path)
    extra = header.pop("__metadata__", {})
    _require(isinstance(extra, dict), "not an epg map (malformed metadata)", path)
    meta_text = extra.get(FORMAT_NAME)
    if meta_text is None:
        raise MapFileError("not an epg map (a safetensors file without epg metadata)", path)
    sealed = HEADER_CHECKSUM_KEY in extra
    if sealed:
        check_header_checksum(size_bytes, text, extra[HEADER_CHECKSUM_KEY], path)
    meta = _parse_json(meta_text, "epg metadata", path)
    validate_tensor_table(header, file_size - 8 - header_size, path)
    validate_metadata(meta, set(header), path)
    _require(sealed or meta["format_version"] < HEADER_CHECKSUM_VERSION,
             f"the header has no checksum ('{HEADER_CHECKSUM_KEY}'), which format "
             f"{meta['format_version']} requires: the file is damaged or was not written by epg", path)
    return header, meta, 8 + header_size


def check_header_checksum(size_field: bytes, header: bytes, stored: Any, path: Path) -> None:
    """Compare the raw header with the CRC-32 it stores; any changed byte is one MapFileError."""
    span = _checksum_span(header)
    if not isinstance(stored, str) or span is None or header[span[0]:span[1]].decode("ascii", "replace") \
            != stored or _header_crc(size_field, header, span) != stored:
        raise MapFileError("the header does not match its checksum: the file is damaged "
                           "(its metadata, e.g. the grid, intrinsics or encoder settings, cannot "
                           "be trusted)", path)


def _read_arrays(path: Path, header: dict[str, Any], data_start: int,
                 mmap: bool) -> dict[str, NDArray[Any]]:
    arrays: dict[str, NDArray[Any]] = {}
    for name, info in header.items():
        dtype = _DTYPES[info["dtype"]]
        begin, end = info["data_offsets"]
        shape = tuple(info["shape"])
        if end == begin:
            arrays[name] = np.zeros(shape, dtype=dtype)
        elif mmap:
            arrays[name] = np.memmap(path, dtype=dtype, mode="r", offset=data_start + begin, shape=shape)
        else:
            with open(path, "rb") as f:
                f.seek(data_start + begin)
                arrays[name] = np.frombuffer(f.read(end - begin), dtype=dtype).reshape(shape)
    return arrays


def _expected_checksums(meta: dict[str, Any]) -> dict[str, str]:
    sums = meta.get("checksums")
    return dict(sums["tensors"]) if isinstance(sums, dict) else {}


def check_tensor(name: str, array: NDArray[Any], expected: dict[str, str], path: str | Path | None) -> None:
    """Compare `array` with its stored checksum (no-op for format 1 maps, which have none)."""
    want = expected.get(name)
    if want is not None and tensor_checksum(array) != want:
        raise MapFileError(f"tensor '{name}' does not match its checksum: the file is damaged "
                           "(run 'epg verify' for the full list)", path)


def _check_node_arrays(arrays: dict[str, NDArray[Any]], n: int, version: int, path: Path) -> None:
    pose_dtypes = _POSE_DTYPES if version >= 3 else _OLD_POSE_DTYPES
    for name, dtype in (pose_dtypes | _NODE_DTYPES).items():
        if name not in arrays:
            raise MapFileError(f"map lacks the tensor '{name}'", path)
        if arrays[name].dtype != dtype:
            raise MapFileError(f"tensor '{name}' is {arrays[name].dtype}, expected {np.dtype(dtype)}", path)
    pose_shapes = {"node/position": (n, 3), "node/rotation": (n, 3, 3)} if version >= 3 else \
        {"node/pose": (n, 3, 4)}
    shapes = pose_shapes | {"node/key": (n, 5), "node/timestamp": (n,), "node/frame": (n,),
              "node/sequence": (n,), "node/score": (n,), "node/path_end": (n,)}
    for name, shape in shapes.items():
        if arrays[name].shape != shape:
            raise MapFileError(f"{name} has shape {arrays[name].shape}, expected {shape}", path)
    e = arrays["edge/index"].shape[0] if arrays["edge/index"].ndim else -1
    if arrays["edge/index"].shape != (e, 2) or arrays["edge/kind"].shape != (e,) or \
            arrays["edge/length"].shape != (e,):
        raise MapFileError("edge tensors disagree in shape", path)
    for name in (*pose_shapes, "node/timestamp", "node/score", "edge/length"):
        if first_non_finite_row(arrays[name]) is not None:
            raise MapFileError(f"{name} holds non-finite values (NaN or inf)", path)
    for name, array in arrays.items():
        if name.startswith("embedding/") and (array.ndim != 2 or array.shape[0] != n or array.shape[1] < 1):
            raise MapFileError(f"{name} has shape {array.shape}, expected ({n}, d)", path)
        if name.startswith("state/") and name.count("/") < 2:
            raise MapFileError(f"tensor name '{name}' lacks its modality", path)


def _decreases(values: NDArray[Any], chunk: int = 1 << 20) -> bool:
    """Whether any value is below the one before it (read in chunks: no N-sized temporaries)."""
    return any(bool((np.diff(values[a:a + chunk + 1]) < 0).any()) for a in range(0, len(values), chunk))


def _frame_paths(arrays: dict[str, NDArray[Any]], meta: dict[str, Any], n: int, path: Path) -> FramePaths:
    raw_paths, ends = arrays["node/path_bytes"], arrays["node/path_end"]
    if n and (ends[0] < 0 or ends[-1] != len(raw_paths) or _decreases(ends)):
        raise MapFileError("frame path table is corrupt", path)
    prefix, suffix = meta.get("frame_path_affixes", ["", ""])
    return FramePaths(raw_paths, ends, str(prefix), str(suffix))


def load_map(path: str | Path, mmap: bool = True, verify: bool = False) -> EmbeddingPoseGraph:
    """Read a map; node and embedding arrays are memory-mapped (read-only) when `mmap`.

    The header is validated first; the node table, edges, encoder state, codecs and extras are
    compared with their checksums (embeddings and codes on first read); non-finite poses are
    refused. `verify`: compare every tensor now and test the embeddings for NaN and inf, as
    a command that writes the map back must (a damaged map is never rewritten with fresh
    checksums). Any damage is one MapFileError."""
    path = Path(path)
    header, meta, data_start = read_header(path)
    arrays = _read_arrays(path, header, data_start, mmap)
    expected = _expected_checksums(meta)
    for name, array in arrays.items():
        if verify or (name.startswith(LOAD_CHECKED_PREFIXES)
                      and not name.startswith(LAZILY_CHECKED_PREFIXES)):
            check_tensor(name, array, expected, path)
    n = int(meta["nodes"])
    version = int(meta["format_version"])
    _check_node_arrays(arrays, n, version, path)
    poses = _node_poses(arrays, n, version)
    frame_paths = _frame_paths(arrays, meta, n, path)
    state, codec_state = _fitted_state(arrays)
    try:
        graph = _assemble_graph(arrays, meta, poses, frame_paths, state, codec_state)
    except MapFileError as exc:
        raise MapFileError(str(exc), path) from None
    except (KeyError, ValueError, TypeError) as exc:
        raise MapFileError(f"map metadata is malformed ({exc})", path) from None
    graph.source = MapSource(path, expected, set(arrays) if verify else set())
    if verify:
        for modality in graph.embeddings:
            graph.embedding(modality)
    return graph


FittedState = dict[str, dict[str, NDArray[Any]]]
"""Fitted arrays by modality, then by name."""


def _node_poses(arrays: dict[str, NDArray[Any]], n: int, version: int) -> NDArray[np.float64] | StoredPoses:
    """The nodes' poses: the stored rotations and positions as they are (format 3 on: the
    graph makes 4x4 matrices only when asked), or 4x4 T_world_cam from the 3x4 poses of
    formats 1 and 2."""
    if version >= 3:
        return StoredPoses(arrays["node/rotation"], arrays["node/position"])
    poses = np.zeros((n, 4, 4))
    poses[:, :3, :] = arrays["node/pose"]
    poses[:, 3, 3] = 1.0
    return poses


def _fitted_state(arrays: dict[str, NDArray[Any]]) -> tuple[FittedState, FittedState]:
    """The encoders' fitted arrays (`state/<modality>/<name>`) and the codecs' arrays
    (`codec/<modality>/<name>`), each {modality: {name: array}}."""
    state: FittedState = {}
    codec_state: FittedState = {}
    for name, array in arrays.items():
        if name.startswith(("state/", "codec/")):
            kind, modality, key = name.split("/", 2)
            (state if kind == "state" else codec_state).setdefault(modality, {})[key] = array
    return state, codec_state


def _assemble_graph(arrays: dict[str, NDArray[Any]], meta: dict[str, Any],
                    poses: NDArray[np.float64] | StoredPoses,
                    frame_paths: FramePaths, state: FittedState, codec_state: FittedState
                    ) -> EmbeddingPoseGraph:
    """The graph of checked `arrays` and `meta`; a code without its codec record is a
    MapFileError (without the path: the caller adds it), malformed metadata a KeyError,
    ValueError or TypeError."""
    records = meta.get("codecs", {})
    if not isinstance(records, dict):
        raise MapFileError("map header 'codecs' is not an object")
    codes = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("code/")}
    unrecorded = sorted(set(codes) - set(records))
    if unrecorded:
        raise MapFileError(f"map stores codes of {', '.join(unrecorded)} without a codec record")
    codecs = {m: PQCodec.from_saved(r, codec_state.get(m, {})) for m, r in records.items()}
    return EmbeddingPoseGraph(
        grid=GridConfig.from_dict(meta["grid"]), poses=cast(NDArray[np.float64], poses),
        keys=arrays["node/key"],
        timestamps=arrays["node/timestamp"], frame_index=arrays["node/frame"],
        sequence=arrays["node/sequence"], scores=arrays["node/score"],
        frame_paths=frame_paths,
        embeddings={k.split("/", 1)[1]: v for k, v in arrays.items()
                    if k.startswith("embedding/")},
        encoders=meta.get("encoders", {}), encoder_state=state,
        edges=arrays["edge/index"], edge_kind=arrays["edge/kind"],
        edge_length=arrays["edge/length"], sequences=meta.get("sequences", []),
        build=meta.get("build", {}),
        extras={k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("extra/")},
        software=meta.get("software", ""), codes=codes, codecs=codecs)


@dataclass
class MapSource:
    """Where a loaded map came from and the checksums its file stores (empty for format 1)."""

    path: Path
    checksums: dict[str, str] = field(default_factory=dict)
    checked: set[str] = field(default_factory=set)
    """Tensors already found intact."""

    def check(self, name: str, array: NDArray[Any]) -> None:
        """Compare a tensor read later (embeddings, codes, a stored index) with its checksum,
        once per tensor."""
        if name not in self.checked:
            check_tensor(name, array, self.checksums, self.path)
            self.checked.add(name)


@dataclass
class VerifyReport:
    """What `epg verify` found: tensors checked, problems (empty: the file is intact)."""

    path: Path
    format_version: int
    tensors: int
    bytes: int
    problems: list[str]
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_map(path: str | Path) -> VerifyReport:
    """Validate a map completely: the header against its checksum and schema, every tensor
    against its checksum, and the load-time checks (shapes, finite poses), plus finite
    embeddings. Raises MapFileError when the header itself is damaged or unusable; damaged
    tensors are listed in the report."""
    import time

    start = time.perf_counter()
    path = Path(path)
    header, meta, data_start = read_header(path)
    arrays = _read_arrays(path, header, data_start, mmap=True)
    expected = _expected_checksums(meta)
    problems: list[str] = []
    version = int(meta["format_version"])
    notes = [] if expected else [f"format version {version} stores no checksums "
                                 "(rebuild the map to add them); checked the structure only"]
    if expected and version < HEADER_CHECKSUM_VERSION:
        notes.append(f"format version {version} stores no header checksum (rebuild the map to add "
                     "it); checked the tensors and the header's structure")
    for name, array in sorted(arrays.items()):
        want = expected.get(name)
        if want is not None and tensor_checksum(array) != want:
            problems.append(f"tensor '{name}' does not match its checksum")
    if not problems:
        try:
            graph = load_map(path)
            for modality in graph.embeddings:
                graph.embedding(modality)
        except MapFileError as exc:
            problems.append(str(exc).removeprefix(f"{path}: "))
    return VerifyReport(path, version, len(arrays),
                        sum(int(a.nbytes) for a in arrays.values()), problems, notes,
                        time.perf_counter() - start)
