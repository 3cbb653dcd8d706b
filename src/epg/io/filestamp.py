"""What identifies a file's content without reading it (device, inode, size, mtime, ctime):
the server's maps and a live map's own file are checked against the stamp taken when they
were read or written, so a file copied over them is noticed."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class FileStamp:
    """What identifies a file's content without reading it: a change to any field means the
    file on disk is no longer the one loaded (ctime catches a copy that keeps the mtime)."""

    device: int
    inode: int
    size: int
    mtime_ns: int
    ctime_ns: int

    @classmethod
    def of(cls, path: Path) -> FileStamp | None:
        try:
            st = os.stat(path)
        except OSError:
            return None
        return cls(st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)

    def changes(self, now: FileStamp | None) -> list[str]:
        """What differs in `now` (["missing"] when the file is gone)."""
        if now is None:
            return ["missing"]
        changed = []
        if (now.device, now.inode) != (self.device, self.inode):
            changed.append("inode")
        if now.size != self.size:
            changed.append("size")
        if now.mtime_ns != self.mtime_ns:
            changed.append("mtime")
        if not changed and now.ctime_ns != self.ctime_ns:
            changed.append("ctime")
        return changed
