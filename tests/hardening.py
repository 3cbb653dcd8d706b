"""Shared pieces of the hardening (fuzz) tests: small datasets written byte-wise (any file name),
a cheap prepared map, and the rule every CLI run must follow.

Only APIs that existed before the hardening are imported at module level, so the suite can be
run against older code to count what failed before (the new APIs are imported in the tests).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from epg.geometry.trajectory import random_walk

INTERNAL = "internal error"
CAMERA = {"fx": 40, "fy": 40, "cx": 32, "cy": 24, "width": 64, "height": 48, "up": [0, 0, 1]}


def write_bytes(path: str | bytes | Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)


def png_bytes(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def write_dataset(root: str | bytes | Path, n: int = 40, seed: int = 0, depth: bool = False,
                  image_name: bytes = b"f", camera: dict | None = None, shift: float = 0.0,
                  bom: bool = False) -> bytes:
    """A generic-folder dataset (camera.json, poses.csv, PNG images and optional uint16 depth),
    written through bytes paths so names need not be UTF-8. Returns the root as bytes."""
    root_b = os.fsencode(root)
    for sub in (b"", b"/images", b"/depth"):
        os.makedirs(root_b + sub, exist_ok=True)
    write_bytes(root_b + b"/camera.json", json.dumps(camera or CAMERA).encode())
    poses, times = random_walk(n, seed=seed, bound=2.0)
    rng = np.random.default_rng(seed)
    rows = []
    for i, (T, t) in enumerate(zip(poses, times)):
        name = b"images/" + image_name + b"%05d.png" % i
        write_bytes(root_b + b"/" + name, png_bytes(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)))
        depth_name = b""
        if depth:
            depth_name = b"depth/%05d.png" % i
            d = rng.integers(500, 3000, (48, 64)).astype(np.uint16)
            write_bytes(root_b + b"/" + depth_name, png_bytes(d))
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        p = T[:3, 3] + [shift, 0, 0]
        rows.append([os.fsdecode(name), f"{t:.6f}", os.fsdecode(depth_name), *map(str, p), *map(str, q)])
    with open(root_b + b"/poses.csv", "w", newline="", encoding="utf-8", errors="surrogateescape") as f:
        if bom:
            f.write("\ufeff")
        w = csv.writer(f)
        w.writerow(["image", "timestamp", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw"])
        w.writerows(rows)
    return root_b


def build_small_map(dataset: str | bytes | Path, out: Path) -> Path:
    """A map of `dataset` with the weight-free localization encoder (poses only otherwise)."""
    from epg.cli.main import main

    assert main(["build", os.fsdecode(dataset), "-o", str(out), "--quiet", "--dl", "0.5"]) == 0
    return out


def add_word_embeddings(map_path: Path, out: Path) -> Path:
    """The map with semantic embeddings of the tests' WordEncoder (text queries, no weights)."""
    from fakes import WordEncoder

    from epg.graph.storage import load_map, save_map

    graph = load_map(map_path, mmap=False)
    rng = np.random.default_rng(0)
    words = [WordEncoder.words[i] for i in rng.integers(0, len(WordEncoder.words), len(graph))]
    graph.embeddings["semantic"] = WordEncoder().encode_text(words).astype(np.float16)
    graph.encoders["semantic"] = WordEncoder().describe()
    return save_map(graph, out)


def assert_same_bytes(a: bytes | Path, b: bytes | Path) -> None:
    """Two files (or byte strings) are identical. Compared by digest: pytest's diff of two
    megabyte `bytes` takes hours (difflib is quadratic), which once stalled CI."""
    import hashlib

    x = a.read_bytes() if isinstance(a, Path) else a
    y = b.read_bytes() if isinstance(b, Path) else b
    if hashlib.sha256(x).digest() != hashlib.sha256(y).digest():
        first = next((i for i, (u, v) in enumerate(zip(x, y)) if u != v), min(len(x), len(y)))
        raise AssertionError(f"bytes differ: {len(x)} vs {len(y)} bytes, first difference at byte {first}")


def write_old_format(current: Path, out: Path, version: int) -> Path:
    """`current` (a map of this epg's format) rewritten as format 1, 2 or 3: for 1 and 2 float64
    [N, 3, 4] `node/pose`, for 2 and 3 the per-tensor checksums; none has a header checksum."""
    from safetensors.numpy import load_file

    from epg.graph import storage

    _, meta, _ = storage.read_header(current)
    tensors = load_file(str(current))
    if version < 3:
        pose = np.concatenate([tensors.pop("node/rotation").astype(np.float64),
                               tensors.pop("node/position")[:, :, None]], axis=2)
        tensors["node/pose"] = np.ascontiguousarray(pose)
    meta["format_version"] = version
    meta.pop("checksums", None)
    if version >= 2:
        meta["checksums"] = {"algorithm": "crc32", "tensors": {
            name: storage.tensor_checksum(a) for name, a in sorted(tensors.items())}}
    storage.save_file(tensors, out, metadata={"epg": json.dumps(meta)})
    return out


def run_cli(*args: str | bytes, timeout: float = 120, env: dict | None = None) -> subprocess.CompletedProcess:
    """The CLI in a child process (a crash or a hang cannot take the test run with it)."""
    return subprocess.run([sys.executable, "-m", "epg.cli.main", *args], capture_output=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def assert_clean(rc: int, stderr: str | bytes, allowed: tuple[int, ...] = (0, 2)) -> None:
    """The rule for every command on any input: exit 0 or 2 (a one-line error), never a
    traceback, a crash or an internal error."""
    text = stderr.decode("utf-8", "replace") if isinstance(stderr, bytes) else stderr
    assert rc in allowed, f"exit {rc}: {text[-2000:]}"
    assert "Traceback" not in text and INTERNAL not in text, text[-2000:]
    if rc == 2:
        errors = [line for line in text.splitlines() if ": error: " in line]
        assert len(errors) == 1, text[-2000:]


def assert_one_line_error(result: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit 2 and exactly one error line, containing the needles; returns that line."""
    assert_clean(result.returncode, result.stderr, (2,))
    text = result.stderr.decode("utf-8", "replace") if isinstance(result.stderr, bytes) else result.stderr
    line = next(line for line in text.splitlines() if ": error: " in line)
    for needle in needles:
        assert needle in line, line
    return line


def bomb_png(width: int, height: int, truncated: bool = False) -> bytes:
    """A grey PNG of `width` x `height` zeros: a few hundred kB that decode to width x height
    bytes per channel (a decompression bomb). `truncated`: only the header and a scrap of
    data, so that nothing but the header can tell its size (a decoder gives up)."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    packer = zlib.compressobj(9)
    row = b"\0" * (width + 1)
    rows = 1 if truncated else height
    data = b"".join(packer.compress(row) for _ in range(rows)) + packer.flush()
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


def crashed_live_map(folder: Path, frames: int, seed: int) -> Path:
    """A live map FOLDER/walk.epg fed `frames` frames of the tests' walk (color-histogram), then
    left as a crash leaves it: journal unfolded, lock let go. Returns the map's path."""
    from test_builder import INTRINSICS, walk_sequence

    from epg.tasks.live import create_live_map

    folder.mkdir(parents=True, exist_ok=True)
    live = create_live_map(folder, "walk", semantic="none", localization="color-histogram")
    for f in walk_sequence(frames, seed=seed).frames():
        live.add(f.image(), f.pose, f.timestamp, intrinsics=INTRINSICS)
    live._stop = True
    with live._cond:
        live._cond.notify_all()
    live._worker.join()
    live.journal.close()
    live._release_lock()
    return folder / "walk.epg"


def flip_byte(path: Path, offset: int) -> bytes:
    """`path` with the byte at `offset` inverted; returns the new content."""
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))
    return bytes(data)


def frame_records(journal: Path) -> dict[int, dict]:
    """seq -> fields of every whole frame record of a live map's journal."""
    from epg.io.journal import read_journal
    from epg.tasks.live import FRAME

    return {r.meta["seq"]: r.meta for r in read_journal(journal).records if r.kind == FRAME}


def register_word_encoder(patch: object) -> None:
    """Make the tests' WordEncoder (text queries without weights) an encoder by name ("words")."""
    from fakes import WordEncoder

    from epg.encoders import base

    real = base.registered_encoders
    patch.setattr(base, "registered_encoders", lambda: {**real(), "words": WordEncoder})  # type: ignore[attr-defined]
