"""What never changes for given weights, computed once per machine: the user's epg cache.

Entries (a `conse` class-sentence table, an ONNX export of a model) live in
`$EPG_CACHE_DIR`, else `$XDG_CACHE_HOME/epg`, else `~/.cache/epg`. Each is keyed by a
JSON-able description of what made it (the weights' SHA-256, the settings, the backend), is
written atomically (`epg.io.atomic`) and is checked on every read: an entry whose key or
checksum does not match is recomputed, never trusted. A cache folder that cannot be written
only costs the recomputation (the work is never refused for it).

Hashing 90 MB of weights costs 0.2-0.3 s on a busy 2-core machine, more than the rest of a
cold text query; so a file's digest is remembered in `digests.json` beside its size, mtime
and inode, and recomputed when any of them changes (the rule git's index uses).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.errors import EpgError

CACHE_ENV = "EPG_CACHE_DIR"
ARRAYS_FORMAT = "epg-cache-arrays-1"
DIGESTS_FILE = "digests.json"


def cache_dir() -> Path:
    """$EPG_CACHE_DIR, else $XDG_CACHE_HOME/epg, else ~/.cache/epg (not created here)."""
    explicit = os.environ.get(CACHE_ENV)
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "epg"


def key_digest(key: dict[str, Any]) -> str:
    """SHA-256 of a cache key's canonical JSON."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode("utf-8")).hexdigest()


def entry_path(name: str, key: dict[str, Any], suffix: str) -> Path:
    """Where the entry `name` for `key` lives: NAME-KEYDIGEST16.SUFFIX in the cache folder."""
    return cache_dir() / f"{name}-{key_digest(key)[:16]}{suffix}"


def _stat_stamp(path: Path) -> list[int]:
    st = os.stat(path)
    return [st.st_size, st.st_mtime_ns, st.st_ino]


def _hash_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_digests() -> dict[str, Any]:
    with contextlib.suppress(OSError, ValueError):
        table = json.loads((cache_dir() / DIGESTS_FILE).read_text(encoding="utf-8"))
        if isinstance(table, dict):
            return table
    return {}


_DIGESTS: dict[tuple[str, tuple[int, ...]], str] = {}


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file, remembered (per process and in the cache) while its size, mtime and
    inode stay the same."""
    path = Path(path).resolve()
    stamp = _stat_stamp(path)
    memo_key = (str(path), tuple(stamp))
    if memo_key in _DIGESTS:
        return _DIGESTS[memo_key]
    table = _read_digests()
    row = table.get(str(path))
    if isinstance(row, dict) and row.get("stamp") == stamp and isinstance(row.get("sha256"), str):
        digest = str(row["sha256"])
    else:
        digest = _hash_file(path)
        table[str(path)] = {"stamp": stamp, "sha256": digest}
        _store(DIGESTS_FILE, json.dumps(table, sort_keys=True, indent=1).encode("utf-8"))
    _DIGESTS[memo_key] = digest
    return digest


def _store(filename: str, data: bytes) -> bool:
    """Write a cache file atomically; False (and nothing written) when the folder is unusable."""
    from epg.io.atomic import write_bytes_atomic

    try:
        cache_dir().mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(cache_dir() / filename, data)
    except (OSError, EpgError):
        return False
    return True


def load_arrays(name: str, key: dict[str, Any]) -> dict[str, NDArray[Any]] | None:
    """The arrays stored under `name` for `key`, or None when absent, for another key, or
    damaged (any byte changed: their SHA-256 is stored with them)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load

    path = entry_path(name, key, ".safetensors")
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    try:
        arrays = load(raw)
        header = json.loads(raw[8:8 + int.from_bytes(raw[:8], "little")])
        meta = header.get("__metadata__", {})
    except (SafetensorError, ValueError, KeyError, TypeError, AttributeError):
        return None
    if (meta.get("format") != ARRAYS_FORMAT or meta.get("key") != json.dumps(key, sort_keys=True)
            or meta.get("sha256") != _arrays_digest(arrays)):
        return None
    return arrays


def _arrays_digest(arrays: dict[str, NDArray[Any]]) -> str:
    digest = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def save_arrays(name: str, key: dict[str, Any], arrays: dict[str, NDArray[Any]]) -> bool:
    """Store `arrays` under `name` for `key` (atomically); False when the cache is unwritable."""
    from safetensors.numpy import save

    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    meta = {"format": ARRAYS_FORMAT, "key": json.dumps(key, sort_keys=True),
            "sha256": _arrays_digest(arrays)}
    return _store(entry_path(name, key, ".safetensors").name, save(arrays, metadata=meta))


def cached_arrays(name: str, key: dict[str, Any],
                  compute: Callable[[], dict[str, NDArray[Any]]]) -> dict[str, NDArray[Any]]:
    """The arrays for `key` from the cache, else `compute()`d and stored."""
    found = load_arrays(name, key)
    if found is not None:
        return found
    arrays = compute()
    save_arrays(name, key, arrays)
    return arrays


def file_cached(name: str, key: dict[str, Any], suffix: str, companions: Sequence[str] = ()) -> bool:
    """Whether the cache holds the file `name` for `key` (and its `companions`, the files
    beside it that it names, such as an ONNX graph's external weights), unchanged since it
    was recorded."""
    path = entry_path(name, key, suffix)
    with contextlib.suppress(OSError, ValueError):
        stored = json.loads(path.with_name(path.name + ".json").read_text(encoding="utf-8"))
        return (isinstance(stored, dict) and stored.get("key") == json.loads(json.dumps(key))
                and path.is_file() and stored.get("sha256") == file_digest(path)
                and stored.get("companions", {}) == _companion_digests(path, companions))
    return False


def _companion_digests(path: Path, companions: Sequence[str]) -> dict[str, str]:
    return {c: file_digest(path.with_name(path.name + c)) for c in companions}


def cached_file(name: str, key: dict[str, Any], suffix: str, produce: Callable[[Path], None],
                companions: Sequence[str] = ()) -> Path:
    """A file made by `produce(path)` for `key`, from the cache when its recorded SHA-256 still
    matches, else produced again (atomically) and recorded. With `companions` (suffixes),
    `produce` also writes PATH+SUFFIX beside its path: they are made in a private folder and
    moved in before the file that names them. EpgError when the cache folder cannot be
    written (a file has nowhere else to live)."""
    import tempfile

    from epg.io.atomic import TEMP_PREFIX, atomic_output

    path = entry_path(name, key, suffix)
    if file_cached(name, key, suffix, companions):
        return path
    record = path.with_name(path.name + ".json")
    try:
        cache_dir().mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EpgError(f"the epg cache folder cannot be created ({exc.strerror}); set "
                       f"${CACHE_ENV} to a writable folder", cache_dir()) from None
    if companions:
        with tempfile.TemporaryDirectory(prefix=TEMP_PREFIX, dir=cache_dir()) as folder:
            made = Path(folder) / path.name
            produce(made)
            for part in (*(path.name + c for c in companions), path.name):
                os.replace(made.with_name(part), path.with_name(part))
    else:
        with atomic_output(path) as tmp:
            produce(tmp)
    expected: dict[str, Any] = {"key": key, "sha256": file_digest(path)}
    if companions:
        expected["companions"] = _companion_digests(path, companions)
    if not _store(record.name, json.dumps(expected, sort_keys=True, indent=1).encode("utf-8")):
        raise EpgError(f"the epg cache folder cannot be written; set ${CACHE_ENV} to a writable "
                       "folder", cache_dir())
    return path
