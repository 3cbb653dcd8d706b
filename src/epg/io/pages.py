"""Reading a memory-mapped array once without keeping its pages in the process.

A map's checks (CRC-32, the finite test) read every byte of a tensor once; through a memory
map each page read stays in the process's resident set, so checking a 10 M-node map's codes
and node table made 2.9 GB of its 4.8 GB RSS. `scan_chunks` hands out the array in chunks and
afterwards tells the kernel (`madvise(MADV_DONTNEED)`) the checked pages are no longer needed:
a read-only file mapping loses only the page-table entries, the bytes stay in the page cache
(the kernel can then reclaim them first) and a later read faults them back in, unchanged.
"""

from __future__ import annotations

import mmap
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

PAGE = mmap.PAGESIZE


def file_mapping(array: NDArray[Any]) -> tuple[mmap.mmap, int] | None:
    """The read-only file mapping under `array` and the array's first byte's offset in it
    (None for arrays in memory or writable mappings, whose pages must stay)."""
    base: Any = array
    while base is not None and not isinstance(base, mmap.mmap):
        base = getattr(base, "_mmap", None) or getattr(base, "base", None)
    if base is None or base.closed or not array.size:
        return None
    head = np.frombuffer(base, dtype=np.uint8, count=1)
    if head.flags.writeable:
        return None
    return base, int(array.ctypes.data) - int(head.ctypes.data)


def release(array: NDArray[Any], begin: int = 0, end: int | None = None) -> None:
    """Drop the process's mapping of the pages holding bytes [begin, end) of a memory-mapped
    `array` (harmless for a neighbour's bytes on a shared page: they are read back on use);
    a no-op for arrays in memory."""
    found = file_mapping(array)
    if found is None:
        return
    mapping, offset = found
    end = array.nbytes if end is None else end
    first = (offset + begin) // PAGE * PAGE
    last = min(-(-(offset + end) // PAGE) * PAGE, -(-len(mapping) // PAGE) * PAGE)
    if last > first:
        mapping.madvise(mmap.MADV_DONTNEED, first, last - first)


def scan_chunks(array: NDArray[Any], chunk_rows: int) -> Iterator[NDArray[Any]]:
    """`array[i:i + chunk_rows]` in turn; the pages of a memory-mapped array are released
    after each chunk has been used, so one pass over it keeps at most one chunk resident."""
    row_bytes = array.strides[0] if array.ndim else array.nbytes
    contiguous = array.flags.c_contiguous
    for start in range(0, array.shape[0] if array.ndim else 1, chunk_rows):
        yield array[start:start + chunk_rows] if array.ndim else array
        if contiguous:
            release(array, start * row_bytes, (start + chunk_rows) * row_bytes)


def gather_rows(array: NDArray[Any], rows: NDArray[np.int64], span_bytes: int | None = None) -> NDArray[Any]:
    """`array[rows]` (a copy); a memory-mapped array's mapping is released afterwards, since a
    read fault maps the pages around each row too (64 KB on Linux): a re-ranking service reading
    100 scattered rows a query would otherwise end with a 10 M-node map's codes all resident.

    `span_bytes`: many rows spread over a large tensor (a codec's training sample) are read a
    span of the array at a time, each span's pages released before the next, so at most about
    one span is resident at once: a fault may map the whole page-cache folio around a row,
    and 5,000 rows spread over a 1 GB tensor left all of it resident (measured, 2026-12-25)."""
    picked = np.asarray(rows, dtype=np.int64)
    row_bytes = array.strides[0] if array.ndim else 0
    if span_bytes is None or not picked.size or row_bytes <= 0 or not array.flags.c_contiguous \
            or picked.min() < 0 or file_mapping(array) is None:
        out = array[rows]
        release(array)
        return out
    out = np.empty((len(picked), *array.shape[1:]), array.dtype)
    span = max(1, span_bytes // row_bytes)
    block = picked // span
    order = np.argsort(block, kind="stable")
    for group in np.split(order, np.flatnonzero(np.diff(block[order])) + 1):
        out[group] = array[picked[group]]
        first = int(block[group[0]]) * span
        release(array, first * row_bytes, (first + span) * row_bytes)
    return out
