"""The `.epg` map file: one safetensors file (no pickle), memory-mapped on load.

Layout: safetensors tensors plus a JSON document in the header metadata under the key `epg`.

- `node/pose` float64 [N, 3, 4], `node/key` int32 [N, 5], `node/timestamp` float64 [N],
  `node/frame` int32 [N], `node/sequence` int16 [N], `node/score` float32 [N],
  `node/path_bytes` uint8 [B] + `node/path_end` int32 [N] (UTF-8 frame paths, concatenated)
- `embedding/<modality>` float16 [N, d]
- `edge/index` int32 [E, 2], `edge/kind` uint8 [E], `edge/length` float32 [E]
- `code/<modality>` uint8 [N, code_size]: product-quantised embeddings (`epg.graph.codec`),
  beside or instead of `embedding/<modality>`; `codec/<modality>/<name>`: the codec's arrays
- `state/<modality>/<name>`: fitted encoder arrays; `extra/<name>`: optional arrays
- metadata `epg`: format name and version, software version, grid, encoders, codecs (one
  record per coded modality, checked on load), sequences, build.

Writes go to a hidden temporary file beside the target, then `os.replace`, so a crash or an
interrupt never leaves a partial map under the target name. The file contains no wall-clock
time, so building the same data twice gives identical bytes.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from safetensors.numpy import save_file

from epg import __version__
from epg.errors import MapFileError
from epg.geometry.grid import GridConfig
from epg.graph.codec import PQCodec
from epg.graph.epg import EmbeddingPoseGraph
from epg.io.atomic import atomic_output

FORMAT_NAME = "epg"
FORMAT_VERSION = 1
_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64,
           "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "U16": np.uint16,
           "U32": np.uint32, "U64": np.uint64, "BOOL": np.bool_}
_NODE_DTYPES = {"node/pose": np.float64, "node/key": np.int32, "node/timestamp": np.float64,
                "node/frame": np.int32, "node/sequence": np.int16, "node/score": np.float32,
                "node/path_bytes": np.uint8, "node/path_end": np.int32, "edge/index": np.int32,
                "edge/kind": np.uint8, "edge/length": np.float32}


def path_affixes(paths: list[str]) -> tuple[str, str]:
    """Longest prefix and suffix shared by all frame paths (stored once, not per node)."""
    if not paths:
        return "", ""
    prefix = os.path.commonprefix(paths)
    rest = [p[len(prefix):] for p in paths]
    suffix = os.path.commonprefix([r[::-1] for r in rest])[::-1]
    return prefix, suffix


def _tensors(graph: EmbeddingPoseGraph, affixes: tuple[str, str]) -> dict[str, NDArray[Any]]:
    prefix, suffix = affixes
    paths = [p[len(prefix):len(p) - len(suffix)].encode("utf-8") for p in graph.frame_paths]
    ends = np.cumsum([len(p) for p in paths], dtype=np.int64)
    if ends.size and ends[-1] > np.iinfo(np.int32).max:
        raise MapFileError("frame paths exceed 2 GiB")
    tensors: dict[str, NDArray[Any]] = {
        "node/pose": np.ascontiguousarray(graph.poses[:, :3, :], dtype=np.float64),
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


def _metadata(graph: EmbeddingPoseGraph, affixes: tuple[str, str]) -> dict[str, Any]:
    return {
        "frame_path_affixes": list(affixes),
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "software": f"epg {__version__}",
        "nodes": len(graph),
        "grid": graph.grid.to_dict(),
        "encoders": graph.encoders,
        "codecs": {m: c.record() for m, c in graph.codecs.items()},
        "sequences": graph.sequences,
        "build": graph.build,
    }


def save_map(graph: EmbeddingPoseGraph, path: str | Path) -> Path:
    """Write `graph` to `path` atomically; returns the path."""
    graph.validate()
    path = Path(path)
    if not path.parent.is_dir():
        raise MapFileError(f"folder '{path.parent}' does not exist", path)
    affixes = path_affixes(graph.frame_paths)
    meta = json.dumps(_metadata(graph, affixes), sort_keys=True, separators=(",", ":"))
    with atomic_output(path) as tmp:
        save_file(_tensors(graph, affixes), str(tmp), metadata={FORMAT_NAME: meta})
    return path


def read_header(path: str | Path) -> tuple[dict[str, Any], dict[str, Any], int]:
    """(tensor table, epg metadata, byte offset of the data) of a map file, without its data."""
    path = Path(path)
    if not path.is_file():
        raise MapFileError("no such map file", path)
    try:
        with open(path, "rb") as f:
            size_bytes = f.read(8)
            if len(size_bytes) != 8:
                raise MapFileError("not an epg map (file too short)", path)
            (header_size,) = struct.unpack("<Q", size_bytes)
            if header_size > min(path.stat().st_size, 1 << 30):
                raise MapFileError("not an epg map (bad header size)", path)
            header = json.loads(f.read(header_size))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise MapFileError("not an epg map (unreadable header)", path) from None
    meta_text = header.pop("__metadata__", {}).get(FORMAT_NAME)
    if meta_text is None:
        raise MapFileError("not an epg map (a safetensors file without epg metadata)", path)
    meta = json.loads(meta_text)
    if meta.get("format") != FORMAT_NAME:
        raise MapFileError("not an epg map", path)
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise MapFileError(
            f"map format version {version} (written by {meta.get('software')}) is not the "
            f"version {FORMAT_VERSION} this epg {__version__} reads; rebuild the map", path)
    return header, meta, 8 + header_size


def load_map(path: str | Path, mmap: bool = True) -> EmbeddingPoseGraph:
    """Read a map; node and embedding arrays are memory-mapped (read-only) when `mmap`."""
    path = Path(path)
    header, meta, data_start = read_header(path)
    file_size = path.stat().st_size
    arrays: dict[str, NDArray[Any]] = {}
    for name, info in header.items():
        dtype = _DTYPES.get(info.get("dtype"))
        begin, end = info["data_offsets"]
        shape = tuple(info["shape"])
        if dtype is None or data_start + end > file_size or end - begin != (
                int(np.prod(shape)) * np.dtype(dtype).itemsize):
            raise MapFileError(f"tensor '{name}' is corrupt or truncated", path)
        if end == begin:
            arrays[name] = np.zeros(shape, dtype=dtype)
        elif mmap:
            arrays[name] = np.memmap(path, dtype=dtype, mode="r", offset=data_start + begin,
                                     shape=shape)
        else:
            with open(path, "rb") as f:
                f.seek(data_start + begin)
                arrays[name] = np.frombuffer(f.read(end - begin), dtype=dtype).reshape(shape)
    for name, dtype in _NODE_DTYPES.items():
        if name not in arrays:
            raise MapFileError(f"map lacks the tensor '{name}'", path)
        if arrays[name].dtype != dtype:
            raise MapFileError(f"tensor '{name}' is {arrays[name].dtype}, expected "
                               f"{np.dtype(dtype)}", path)
    n = int(meta["nodes"])
    pose34 = arrays["node/pose"]
    if pose34.shape != (n, 3, 4):
        raise MapFileError(f"node/pose has shape {pose34.shape}, expected ({n}, 3, 4)", path)
    poses = np.zeros((n, 4, 4))
    poses[:, :3, :] = pose34
    poses[:, 3, 3] = 1.0
    raw_paths = bytes(arrays["node/path_bytes"])
    ends = np.asarray(arrays["node/path_end"], dtype=np.int64)
    if ends.shape != (n,) or (n and ends[-1] != len(raw_paths)):
        raise MapFileError("frame path table is corrupt", path)
    starts = np.concatenate(([0], ends[:-1]))
    prefix, suffix = meta.get("frame_path_affixes", ["", ""])
    frame_paths = [prefix + raw_paths[s:e].decode("utf-8") + suffix
                   for s, e in zip(starts.tolist(), ends.tolist())]
    state: dict[str, dict[str, NDArray[Any]]] = {}
    codec_state: dict[str, dict[str, NDArray[Any]]] = {}
    for name, array in arrays.items():
        if name.startswith(("state/", "codec/")):
            kind, modality, key = name.split("/", 2)
            (state if kind == "state" else codec_state).setdefault(modality, {})[key] = array
    try:
        records = meta.get("codecs", {})
        if not isinstance(records, dict):
            raise MapFileError("map header 'codecs' is not an object")
        codes = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("code/")}
        unrecorded = sorted(set(codes) - set(records))
        if unrecorded:
            raise MapFileError(f"map stores codes of {', '.join(unrecorded)} without a codec record")
        codecs = {m: PQCodec.from_saved(r, codec_state.get(m, {})) for m, r in records.items()}
        return EmbeddingPoseGraph(
            grid=GridConfig.from_dict(meta["grid"]), poses=poses, keys=arrays["node/key"],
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
    except MapFileError as exc:
        raise MapFileError(str(exc), path) from None
    except (KeyError, ValueError, TypeError) as exc:
        raise MapFileError(f"map metadata is malformed ({exc})", path) from None
