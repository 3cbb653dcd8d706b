"""Atomic outputs: every file epg writes goes through here.

The bytes go to a temporary file beside the target (`.epg-tmp-PID-XXXXXX.NAME`, so it keeps
the target's extension and is recognisable), are fsynced, and the file is renamed onto the
target; on any failure the temporary file is removed. A crash, an interrupt or a full disk
never leaves a partial file under the target's name, and never destroys what was there.

A symbolic link as the target is written through: the file it points to is replaced
atomically (the temporary file is made beside it, so the rename stays on its filesystem) and
the link is kept, so `epg index link.epg` indexes the map the link names, as `cp` or an
editor would; a dangling link is refused. Before any work, `check_output` refuses targets
that must not be replaced: special files
(a character device, a FIFO, a socket), folders, an input of the same command, a folder that
does not exist or cannot be written (a read-only mount, /proc), an unknown extension. Write
errors during the work become one EpgError naming the path and the reason. Temporary files
left by processes that died (kill -9) are removed on the next write to that folder. Files get
the permissions of the user's umask, like any file the user creates.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
import stat
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from epg.errors import EpgError

TEMP_PREFIX = ".epg-tmp-"
_TEMP_NAME = re.compile(r"^\.epg-tmp-(\d+)-[0-9a-f]+\.")
_LEGACY_TEMP_NAME = re.compile(r"^\..+\.partial-(\d+)$")
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO,
                 errno.EFBIG, errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EINVAL, errno.ENXIO,
                 errno.ELOOP, errno.ENAMETOOLONG}


class OutputError(EpgError):
    """An output cannot be written there (or must not be replaced)."""


def current_umask() -> int:
    """The process umask, read without changing it (Linux), else by setting and restoring it."""
    with contextlib.suppress(OSError, ValueError, StopIteration), open("/proc/self/status") as f:
        return int(next(line for line in f if line.startswith("Umask:")).split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def process_alive(pid: int) -> bool:
    """Whether process `pid` runs (on this machine)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OverflowError:
        return False
    return True


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Remove the temporary files of dead processes in `folder`; returns what was removed."""
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        match = _TEMP_NAME.match(entry.name) or _LEGACY_TEMP_NAME.match(entry.name)
        if match is None or process_alive(int(match.group(1))):
            continue
        with contextlib.suppress(OSError):
            if entry.is_file(follow_symlinks=False):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except (ValueError, OSError, RuntimeError):
        return False
    return True


def symlink_target(path: Path) -> Path:
    """The file a symbolic link `path` points to (through every link), which is what a writer
    replaces, so the link keeps naming the new content; `path` itself when not a link. A
    dangling link is refused (its target's folder may not be one the user meant to write to);
    a link loop is left to the caller's stat, which reports it."""
    if not os.path.islink(path):
        return path
    real = Path(os.path.realpath(path))
    if os.path.islink(real):  # a loop: realpath stops inside it
        return path
    if not real.exists():
        raise OutputError(f"is a symbolic link to '{real}', which does not exist; epg writes "
                          "through links to existing files only", path)
    return real


def check_output(path: str | Path, inputs: Iterable[str | Path] = (),
                 suffixes: Iterable[str] | None = None, what: str = "output",
                 replaceable: Callable[[Path], bool] | None = None) -> Path:
    """Refuse, before any work, a target that cannot or must not be written; returns the file
    to write: the target, or for a symbolic link the file it points to (`symlink_target`).

    `inputs` are the command's input files and folders: the target may not be one of them,
    nor an existing file inside an input folder (a dataset's own files) unless
    `replaceable(target)` says it is an earlier output of the same kind (a map). `suffixes`
    are the accepted extensions (lower case, with the dot).
    """
    target = Path(path)
    if suffixes is not None:
        allowed = tuple(suffixes)
        if target.suffix.lower() not in allowed:
            raise OutputError(f"unknown {what} extension '{target.suffix}' (expected "
                              f"{' or '.join(allowed)})", target)
    target = symlink_target(target)
    folder = target.parent
    try:
        st_folder = os.stat(folder)
    except OSError as exc:
        reason = "does not exist" if exc.errno == errno.ENOENT else f"cannot be used ({exc.strerror})"
        raise OutputError(f"folder '{folder}' {reason}", target) from None
    if not stat.S_ISDIR(st_folder.st_mode):
        raise OutputError(f"'{folder}' is not a folder", target)
    try:
        st = os.stat(target)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise OutputError(f"cannot be written ({exc.strerror})", target) from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise OutputError("is a folder, expected a file name", target)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a character device" if stat.S_ISCHR(st.st_mode) else "a FIFO" if
                    stat.S_ISFIFO(st.st_mode) else "a block device" if stat.S_ISBLK(st.st_mode)
                    else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise OutputError(f"is {kind}; epg writes regular files only", target)
    for source in inputs:
        source = Path(source)
        if st is not None and source.is_file() and _same_file(source, target):
            raise OutputError(f"is also an input of this command ({source}); write elsewhere", target)
        if st is not None and source.is_dir() and _inside(target, source) and not (
                replaceable is not None and replaceable(target)):
            raise OutputError(f"would replace a file of the input dataset '{source}'; write the "
                              f"{what} outside it or under a new name", target)
    _probe(target)
    return target


def _probe(target: Path) -> None:
    """Create and remove a temporary file beside `target`: a read-only mount, /proc or a folder
    without write permission fails here, before the work."""
    tmp = target.with_name(f"{TEMP_PREFIX}{os.getpid()}-{secrets.token_hex(4)}.probe")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise OutputError(f"cannot be written ({exc.strerror})", target) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def write_error(exc: BaseException, target: Path) -> OutputError | None:
    """The one-line error for a failed write (None when `exc` is not about writing)."""
    if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
        named = exc.filename
        if isinstance(named, (str, bytes)) and Path(os.fsdecode(named)).name not in (target.name, "") and \
                TEMP_PREFIX not in os.fsdecode(named):
            return None
        return OutputError(f"cannot be written ({exc.strerror or exc})", target)
    text = str(exc)
    if type(exc).__name__ == "SafetensorError" or "No space left" in text:
        return OutputError(f"cannot be written ({text.splitlines()[0] if text else type(exc).__name__})",
                           target)
    return None


@contextlib.contextmanager
def atomic_output(path: str | Path, inputs: Iterable[str | Path] = (),
                  suffixes: Iterable[str] | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; move it onto `path` only if the block succeeds.

    The temporary file exists (empty, with the umask's permissions) when the block starts;
    writers may overwrite it. The checks of `check_output` run first.
    """
    target = check_output(path, inputs, suffixes)
    remove_stale_temps(target.parent)
    tmp = target.with_name(f"{TEMP_PREFIX}{os.getpid()}-{secrets.token_hex(4)}.{target.name}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        os.close(fd)
        yield tmp
        if not tmp.is_file():
            raise OutputError("the writer produced no file", target)
        os.chmod(tmp, 0o666 & ~current_umask())  # writers that replace the file may use 0600
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
        with contextlib.suppress(OSError):
            dir_fd = os.open(target.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
    except Exception as exc:
        error = write_error(exc, target)
        if error is not None:
            raise error from None
        raise
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_bytes_atomic(path: str | Path, data: bytes, inputs: Iterable[str | Path] = (),
                       suffixes: Iterable[str] | None = None) -> Path:
    """Write `data` to `path` atomically."""
    with atomic_output(path, inputs, suffixes) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str, inputs: Iterable[str | Path] = (),
                      suffixes: Iterable[str] | None = None) -> Path:
    """Write `text` (UTF-8) to `path` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"), inputs, suffixes)
