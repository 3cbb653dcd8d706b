"""The settings of `epg serve`, declared once: `serve()` reads them and the command's flags take
their defaults from them (tests/test_defaults.py fails when a flag's default drifts). No web
framework is imported here, so `epg serve --help` stays fast and works without the extra."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

LOG_LEVELS = ("critical", "error", "warning", "info", "debug")
LIVE_FSYNC = ("batch", "interval")
"""The live journal's fsync policies a server offers (`epg.io.journal.FSYNC_POLICIES`)."""


@dataclass(frozen=True)
class ServeSettings:
    """Where the server listens, who may call it, and the limits every client is held to."""

    host: str = "127.0.0.1"
    port: int = 8765
    """0 picks a free port."""
    token: str | None = None
    """Require `Authorization: Bearer TOKEN` on every /api call (needed off loopback)."""
    no_auth: bool = False
    """Allow a non-loopback host without a token."""
    max_upload_mb: float = 20.0
    """Largest request body, e.g. an uploaded image."""
    header_timeout_s: float = 10.0
    """A request's headers must arrive within this time (a browser sends them in one packet)."""
    body_timeout_s: float = 60.0
    """A request's body must arrive whole within this time."""
    max_client_connections: int = 64
    """Connections one client address may hold (a browser opens about 6 per host; a script's
    connection pool often 10-100)."""
    device: str | None = None
    threads: int | None = 1
    """Torch and ONNX Runtime threads per encoder call (None: their defaults). A request's
    encoding runs on one core: requests to one map take turns anyway, and on a loaded 2-core
    machine one torch thread encoded a text 3-20x faster than two (bench_serve)."""
    log_level: str = "warning"
    live_dir: Path | None = None
    """Live maps are created (POST /api/maps), journalled and compacted here; every map in it is
    served live (docs/design.md section 25)."""
    fsync: str = "batch"
    """Live journal: fsync every request before its answer (batch), or every 0.2 s (interval: a
    crash loses at most that window)."""
