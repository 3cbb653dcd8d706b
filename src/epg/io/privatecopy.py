"""Private copies of the map files a process memory-maps: no other process can change them.

A memory map of a file another process may write is a hazard: `cp new old` truncates the
mapped inode in place (SIGBUS on the next read of a lost page) or rewrites its bytes. A copy
in a directory of this process's own (mode 0700, `tempfile.mkdtemp`) is a new inode; once
mapped it is unlinked (`PrivateCopies.copy`), so no path reaches it at all: the mappings keep
the inode alive and the kernel frees its blocks when the last mapping goes. Only a process
killed while copying leaves a file: each directory holds an flock for its owner's life, and
the next `PrivateCopies` in the same parent removes the directories nobody holds (pids would
be fooled by another pid namespace sharing the folder, or by a reused pid).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
import weakref
from collections.abc import Iterator
from pathlib import Path

from epg.errors import EpgError, MapFileError
from epg.io.filestamp import FileStamp

DIR_PREFIX = "epg-private-"
LOCK_NAME = ".owner"
SPACE_RESERVE = 64 * 2**20
"""Bytes left free beside a copy (a full disk fails everyone else's writes too)."""


def _hold(folder: Path) -> int:
    """An open descriptor of `folder`'s lock file, flocked (OSError when someone holds it)."""
    fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise
    return fd


def remove_abandoned(parent: Path, prefix: str = DIR_PREFIX) -> list[Path]:
    """Remove the private-copy directories in `parent` whose owner is gone (their lock is
    free: a process killed while copying); returns what was removed."""
    removed: list[Path] = []
    with contextlib.suppress(OSError):
        for entry in os.scandir(parent):
            if not entry.name.startswith(prefix) or not entry.is_dir(follow_symlinks=False):
                continue
            try:
                fd = _hold(Path(entry.path))
            except OSError:
                continue
            shutil.rmtree(entry.path, ignore_errors=True)
            os.close(fd)
            removed.append(Path(entry.path))
    return removed


def _remove(root: Path, fd: int) -> None:
    shutil.rmtree(root, ignore_errors=True)
    with contextlib.suppress(OSError):
        os.close(fd)


class PrivateCopies:
    """A 0700 directory of this process's own in `parent` (default: the system's temporary
    folder) for private copies of files; removed by `close()` or at exit."""

    def __init__(self, parent: str | Path | None = None) -> None:
        self.parent = Path(parent) if parent is not None else Path(tempfile.gettempdir())
        if not self.parent.is_dir():
            raise EpgError("the folder for private map copies does not exist", self.parent)
        remove_abandoned(self.parent)
        try:
            self.root = Path(tempfile.mkdtemp(prefix=DIR_PREFIX, dir=self.parent))
            fd = _hold(self.root)
        except OSError as exc:
            reason = exc.strerror or str(exc)
            raise EpgError(f"cannot make a private folder there ({reason})", self.parent) from None
        self._finalizer = weakref.finalize(self, _remove, self.root, fd)

    def close(self) -> None:
        """Remove the directory (copies already unlinked live on in their mappings)."""
        self._finalizer()

    def check_space(self, source: Path, size: int) -> None:
        """MapFileError naming both folders when a copy of `size` bytes would not fit."""
        free = shutil.disk_usage(self.root).free
        if free < size + SPACE_RESERVE:
            raise MapFileError(f"not enough space for a private copy in {self.parent} ({size / 1e6:,.0f} MB "
                           f"needed, {free / 1e6:,.0f} MB free): free space, give --copy-dir on another "
                           "disk, or --map-memory read (RAM equal to the file)", source)

    @contextlib.contextmanager
    def copy(self, source: Path) -> Iterator[tuple[Path, FileStamp]]:
        """A private copy of `source` and the source's stamp, the copy unlinked on leaving
        (map it inside the block). A source that changed while it was copied is refused, as
        a copy that may mix two versions; a failed copy is one MapFileError."""
        before = FileStamp.of(source)
        if before is None:
            raise MapFileError("map file is missing", source)
        self.check_space(source, before.size)
        fd, name = tempfile.mkstemp(prefix="copy-", suffix=source.suffix, dir=self.root)
        os.close(fd)
        copy = Path(name)
        try:
            try:
                shutil.copyfile(source, copy)
            except OSError as exc:
                raise MapFileError(f"cannot copy it to {self.root} ({exc.strerror or exc})", source) from None
            if before.changes(FileStamp.of(source)):
                raise MapFileError("the map file changed while it was copied; try again", source)
            yield copy, before
        finally:
            copy.unlink(missing_ok=True)
