"""An append-only journal of checksummed, self-delimiting records (a live map's, see
docs/format.md "Live map journal").

Each record is `EPGJ` (4 bytes), kind (u8), payload length (u32 LE), CRC-32 of kind, length
and payload (u32 LE), then the payload: a u32 LE length, that many bytes of UTF-8 JSON (the
record's fields) and the record's binary blob (image bytes; its parts' sizes are in the JSON).
Records are only ever appended. A record that is short, has the wrong magic or the wrong
checksum is skipped to the next whole record (damage in the middle, e.g. one flipped byte,
costs that record only); with no whole record after it, it is a torn last record (a crash
during its write), reported and cut off before anything is appended again.

`fsync` policy: `batch` syncs after every `Journal.sync()` call (a live map calls it once per
batch of frames, before their answer: an acknowledged frame is on disk), `interval` syncs at
most every `interval_s` (a crash loses at most the frames of that window; `synced` says which
were durable), `none` leaves it to the OS (tests).
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import struct
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from epg.errors import EpgError

MAGIC = b"EPGJ"
HEAD = struct.Struct("<4sBII")
META_LEN = struct.Struct("<I")
MAX_RECORD = 256 << 20
"""A length field beyond this is damage, not a record."""
FsyncPolicy = Literal["batch", "interval", "none"]
FSYNC_POLICIES: tuple[FsyncPolicy, ...] = ("batch", "interval", "none")


class JournalError(EpgError):
    """A journal that cannot be read or written."""


@dataclass(frozen=True)
class Record:
    """One whole record: its kind, JSON fields and where its blob lies in the file."""

    kind: int
    meta: dict[str, Any]
    blob_offset: int
    blob_length: int
    end: int
    """File offset just past the record."""
    start: int = -1
    """File offset of its magic."""


def _crc(kind: int, length: int, payload: bytes) -> int:
    return zlib.crc32(payload, zlib.crc32(struct.pack("<BI", kind, length))) & 0xFFFFFFFF


def encode_record(kind: int, meta: dict[str, Any], blob: bytes = b"") -> bytes:
    """The bytes of one record."""
    text = json.dumps(meta, separators=(",", ":")).encode()
    payload = META_LEN.pack(len(text)) + text + blob
    return HEAD.pack(MAGIC, kind, len(payload), _crc(kind, len(payload), payload)) + payload


@dataclass(frozen=True)
class JournalScan:
    """What reading a journal found: its whole records, where they end, the damaged stretches
    it skipped in the middle (offset, length, what was wrong) and what was wrong past the last
    whole record (a torn tail; None: the file ends cleanly)."""

    records: list[Record]
    end: int
    skipped: list[tuple[int, int, str]]
    tail: str | None

    def problem(self) -> str | None:
        """Everything that was not read, in one line (None: every byte was a whole record)."""
        parts = [f"{why} at byte {at} ({length} bytes skipped)" for at, length, why in self.skipped]
        if self.tail:
            parts.append(self.tail)
        return "; ".join(parts) or None


def _record_at(data: bytes | mmap.mmap, offset: int) -> tuple[Record | None, str]:
    """The whole record at `offset`, or None and what is wrong there."""
    size = len(data)
    if size - offset < HEAD.size:
        return None, "a short record header"
    magic, kind, length, crc = HEAD.unpack_from(data, offset)
    if magic != MAGIC or length > MAX_RECORD or length < META_LEN.size:
        return None, "a damaged record header"
    start = offset + HEAD.size
    if size - start < length:
        return None, f"a short record ({size - start} of {length} payload bytes)"
    payload = data[start:start + length]
    if _crc(kind, length, payload) != crc:
        return None, "a record with a wrong checksum"
    (meta_len,) = META_LEN.unpack_from(payload)
    try:
        meta = json.loads(payload[META_LEN.size:META_LEN.size + meta_len])
    except (ValueError, RecursionError):
        return None, "a record with unreadable fields"
    if not isinstance(meta, dict):
        return None, "a record whose fields are not an object"
    blob_at = start + META_LEN.size + meta_len
    end = start + length
    return Record(kind, meta, blob_at, end - blob_at, end, offset), ""


def read_journal(path: str | Path) -> JournalScan:
    """Every whole record of the journal at `path`. A record that is damaged (wrong magic,
    length or checksum) is skipped up to the next offset where a whole record starts (its own
    header, length and CRC-32 hold): a flipped byte costs the record it hit, not the ones after
    it. Damage with no whole record after it is the torn tail of a crash."""
    records: list[Record] = []
    skipped: list[tuple[int, int, str]] = []
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return JournalScan([], 0, [], None)
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            offset = end = 0
            while offset < size:
                record, why = _record_at(data, offset)
                if record is not None:
                    records.append(record)
                    offset = end = record.end
                    continue
                found = _next_record(data, offset + 1)
                if found is None:
                    return JournalScan(records, end, skipped, f"{why} at byte {offset} ({size - offset} "
                                                              "bytes dropped)")
                skipped.append((offset, found - offset, why))
                offset = found
    return JournalScan(records, end, skipped, None)


def _next_record(data: mmap.mmap, offset: int) -> int | None:
    """The first offset at or after `offset` where a whole record starts."""
    while True:
        offset = data.find(MAGIC, offset)
        if offset < 0:
            return None
        if _record_at(data, offset)[0] is not None:
            return offset
        offset += 1


def scan(path: str | Path) -> tuple[list[Record], int, str | None]:
    """The whole records of the journal at `path`, the offset where they end, and what was not
    read (None: every byte was a whole record); `read_journal` tells damage from a torn tail."""
    found = read_journal(path)
    return found.records, found.end, found.problem()


class Journal:
    """An open journal: `append` records, `sync` per the policy, `read` blobs back."""

    def __init__(self, path: str | Path, fsync: FsyncPolicy = "batch", interval_s: float = 0.2) -> None:
        if fsync not in FSYNC_POLICIES:
            raise JournalError(f"fsync policy must be one of {', '.join(FSYNC_POLICIES)}, got {fsync!r}")
        self.path = Path(path)
        self.fsync = fsync
        self.interval_s = interval_s
        existed = self.path.exists()
        try:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o666)
        except OSError as exc:
            raise JournalError(f"cannot open the journal ({exc.strerror})", self.path) from None
        self.size = os.fstat(self._fd).st_size
        self.synced_size = self.size
        self.sync_count = 0
        self.sync_seconds = 0.0
        self._last_sync = time.monotonic()
        if not existed:
            _sync_folder(self.path.parent)

    def truncate(self, size: int) -> None:
        """Cut the file to `size` bytes (drop a torn last record before appending)."""
        os.ftruncate(self._fd, size)
        os.fsync(self._fd)
        self.size = self.synced_size = size

    def append(self, kind: int, meta: dict[str, Any], blob: bytes = b"") -> int:
        """Append one record; returns the file offset of its blob."""
        data = encode_record(kind, meta, blob)
        try:
            os.write(self._fd, data)
        except OSError as exc:
            raise JournalError(f"cannot append to the journal ({exc.strerror})", self.path) from None
        blob_at = self.size + len(data) - len(blob)
        self.size += len(data)
        return blob_at

    def sync(self, force: bool = False) -> bool:
        """fsync when the policy asks for it now (`force`: always); True when it synced."""
        if self.size == self.synced_size:
            return False
        due = force or self.fsync == "batch" or (
            self.fsync == "interval" and time.monotonic() - self._last_sync >= self.interval_s)
        if not due or (self.fsync == "none" and not force):
            return False
        start = time.perf_counter()
        os.fsync(self._fd)
        self.sync_seconds += time.perf_counter() - start
        self.sync_count += 1
        self.synced_size = self.size
        self._last_sync = time.monotonic()
        return True

    def read(self, offset: int, length: int) -> bytes:
        """`length` bytes at `offset` (a record's blob)."""
        data = os.pread(self._fd, length, offset)
        if len(data) != length:
            raise JournalError(f"a blob at byte {offset} is cut short", self.path)
        return data

    def close(self) -> None:
        if self._fd >= 0:
            with contextlib.suppress(OSError):
                os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1


def _sync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def rewrite_journal(source: str | Path, target: str | Path, records: list[Record]) -> None:
    """Write `records` of the journal `source`, byte for byte and in order, as the journal
    `target` (atomically: a temporary file synced, then renamed)."""
    target = Path(target)
    temporary = target.with_name(f".{target.name}.rewrite")
    with open(source, "rb") as src, open(temporary, "wb") as out:
        for record in records:
            src.seek(record.start)
            out.write(src.read(record.end - record.start))
        out.flush()
        os.fsync(out.fileno())
    os.replace(temporary, target)
    _sync_folder(target.parent)


def remove_journal(path: str | Path) -> None:
    """Delete a journal durably (its folder entry synced)."""
    path = Path(path)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    _sync_folder(path.parent)
