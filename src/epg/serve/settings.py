"""The settings of `epg serve`, declared once: `serve()` reads them and the command's flags are
generated from their fields (`epg.flags.setting`; tests/test_defaults.py fails when a flag's
default drifts). No web
framework is imported here, so `epg serve --help` stays fast and works without the extra."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from epg.errors import EpgError
from epg.flags import DEVICE_HELP, count, non_negative_float, port_number, positive_float, setting

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")
TOKEN_ENV = "EPG_TOKEN"
"""The environment variable `epg serve` reads its token from when no flag gives one (a
command line is visible to every user of the machine in `ps`; the environment is not)."""
LIVE_FSYNC = ("batch", "interval")
"""The live journal's fsync policies a server offers (`epg.io.journal.FSYNC_POLICIES`)."""
MAP_MEMORY = ("auto", "read", "private-copy")
"""How a served map file is held: read into memory, memory-mapped from a private copy of the
server's (`epg.io.privatecopy`), or by size (`read_whole_max_mb`)."""


@dataclass(frozen=True)
class ServeSettings:
    """Where the server listens, who may call it, and the limits every client is held to."""

    host: str = setting("127.0.0.1", help="address to listen on ({default}: this machine only)")
    port: int = setting(8765, type=port_number, help="port ({default}; 0 picks a free one)")
    """0 picks a free port."""
    token: str | None = setting(
        metavar="TOKEN",
        help="require 'Authorization: Bearer TOKEN' on every /api call (needed off loopback); "
             f"visible in 'ps': prefer --token-file or ${TOKEN_ENV}")
    """Require `Authorization: Bearer TOKEN` on every /api call (needed off loopback)."""
    no_auth: bool = setting(
        False, action="store_true",
        help="allow a non-loopback --host without a token (anyone who reaches it can query)")
    """Allow a non-loopback host without a token."""
    max_upload_mb: float = setting(20.0, type=positive_float(4096.0), metavar="MB",
                                   help="largest request body, e.g. an uploaded image ({default:g})")
    """Largest request body, e.g. an uploaded image."""
    header_timeout_s: float = setting(10.0, flag="--header-timeout", type=positive_float(3600.0), metavar="S",
                                      help="seconds a request's headers may take to arrive ({default:g})")
    """A request's headers must arrive within this time (a browser sends them in one packet)."""
    body_timeout_s: float = setting(60.0, flag="--body-timeout", type=positive_float(3600.0), metavar="S",
                                    help="seconds a request's body may take to arrive whole ({default:g})")
    """A request's body must arrive whole within this time."""
    max_client_connections: int = setting(64, type=count(1, 100_000), metavar="N",
                                          help="connections one client address may hold ({default})")
    """Connections one client address may hold (a browser opens about 6 per host; a script's
    connection pool often 10-100)."""
    device: str | None = setting(help=DEVICE_HELP)
    threads: int | None = setting(
        1, type=count(0, 256),
        help="torch and ONNX Runtime threads per encoder call ({default}: a request per core; 0: their "
             "defaults)")
    """Torch and ONNX Runtime threads per encoder call (None: their defaults). A request's
    encoding runs on one core: requests to one map take turns anyway, and on a loaded 2-core
    machine one torch thread encoded a text 3-20x faster than two (bench_serve)."""
    log_level: str = setting("warning", choices=LOG_LEVELS, help="log level ({default})")
    map_memory: str = setting(
        "auto", choices=MAP_MEMORY,
        help="hold a map file read into RAM (read), or memory-mapped from a private copy on disk that no "
             "other process can change (private-copy: only the pages in use are resident); {default}: a "
             "copy above --read-whole-max-mb")
    """How a map file is held (docs/design.md section 22): read whole (RAM equal to the file),
    or memory-mapped from an unlinked private copy (disk equal to the file, RAM for the pages in
    use); `auto` picks by size. Never a mapping of the given file: `cp` over it would kill the
    server (SIGBUS)."""
    read_whole_max_mb: float = setting(512.0, type=non_negative_float(1e9), metavar="MB",
                                       help="--map-memory auto: a larger map file is served from a "
                                            "private copy ({default:g})")
    """`map_memory` auto: a larger map file is served from a private copy."""
    copy_dir: Path | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        type=Path, metavar="DIR",
        help="where the private copies go, in a 0700 folder of the server's (default: the system's "
             "temporary folder; needs the map's size free)")
    """Where the private copies go, in a 0700 folder of the server's (default: the system's
    temporary folder)."""
    live_dir: Path | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        type=Path, metavar="DIR",
        help="live maps are created (POST /api/maps), journalled and compacted here; every map in DIR is "
             "served live (see 'epg live')")
    """Live maps are created (POST /api/maps), journalled and compacted here; every map in it is
    served live (docs/design.md section 25)."""
    fsync: str = setting("batch", choices=LIVE_FSYNC,
                         help="live journal: fsync every request before its answer (batch), or every 0.2 s "
                              "(interval: a crash loses at most that window)")
    """Live journal: fsync every request before its answer (batch), or every 0.2 s (interval: a
    crash loses at most that window)."""


def read_token_file(path: str | Path) -> str:
    """The token in `path`: its first line, without surrounding whitespace; EpgError naming the
    file when it cannot be read, is empty or holds more than one line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise EpgError(f"cannot read the token file ({reason})", path) from None
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if len(lines) != 1:
        held = "it is empty" if not lines else f"it has {len(lines)}"
        raise EpgError(f"the token file must hold one line, the token ({held})", path)
    return lines[0]


def chosen_token(token: str | None, token_file: str | Path | None, no_auth: bool = False,
                 environ: Mapping[str, str] | None = None) -> str | None:
    """The server's token: `token` (--token), else the one in `token_file` (--token-file), else
    the environment's TOKEN_ENV unless `no_auth`; None for none. Both flags at once, or an empty
    token, are an EpgError."""
    if token is not None and token_file is not None:
        raise EpgError("--token and --token-file contradict each other; give one")
    if token is not None:
        return token
    if token_file is not None:
        return read_token_file(token_file)
    value = (os.environ if environ is None else environ).get(TOKEN_ENV)
    if value is None or no_auth:
        return None
    if not value.strip():
        raise EpgError(f"{TOKEN_ENV} is set but empty; unset it or give the token")
    return value.strip()
