"""Running the API: `serve(...)` in the foreground (what `epg serve` does) or `ServerThread`
in the background (tests, benchmarks, notebooks), both with uvicorn.

Safe by default: a loopback address needs nothing; any other address needs a token (bearer
on every /api call) or an explicit `no_auth`, else `check_exposure` refuses.
"""

from __future__ import annotations

import ipaddress
import socket
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from epg.errors import EpgError
from epg.serve.app import DEFAULT_MAX_UPLOAD_MB, create_app
from epg.serve.service import MapService

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


DEFAULT_THREADS = 1
"""A request's encoding runs on one core: requests to one map take turns anyway, and on a
loaded 2-core machine one torch thread encoded a text 3-20x faster than two (bench_serve)."""


def set_torch_threads(threads: int) -> None:
    if threads < 1:
        raise EpgError(f"--threads must be at least 1, got {threads}")
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(threads)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(host: str, token: str | None, no_auth: bool) -> None:
    """Refuse to listen beyond this machine without a token, unless told `no_auth`."""
    if token is not None and not token.strip():
        raise EpgError("--token must not be empty")
    if token and no_auth:
        raise EpgError("--token and --no-auth contradict each other")
    if not is_loopback(host) and not token and not no_auth:
        raise EpgError(f"--host {host} exposes the maps beyond this machine: give --token TOKEN "
                       "(clients send Authorization: Bearer TOKEN) or --no-auth")


def _config(service: MapService, host: str, port: int, token: str | None, max_upload_mb: float,
            log_level: str) -> Any:
    import uvicorn

    app = create_app(service, token=token, max_upload_mb=max_upload_mb)
    return uvicorn.Config(app, host=host, port=port, log_level=log_level, access_log=False,
                          server_header=False, limit_concurrency=256, timeout_keep_alive=30)


def serve(maps: Mapping[str, str | Path], host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
          token: str | None = None, no_auth: bool = False, max_upload_mb: float = DEFAULT_MAX_UPLOAD_MB,
          device: str | None = None, log_level: str = "warning", announce: Any = print,
          threads: int | None = DEFAULT_THREADS) -> None:
    """Load `maps` ({name: path}) and answer until Ctrl-C. `threads`: torch threads per
    encoder call in this process (None: torch's default)."""
    import uvicorn

    check_exposure(host, token, no_auth)
    if threads is not None:
        set_torch_threads(threads)
    service = MapService(maps, device=device)
    server = uvicorn.Server(_config(service, host, port, token, max_upload_mb, log_level))
    sock = listening_socket(host, port)
    bound = sock.getsockname()[1]
    announce(f"epg serve: http://{host}:{bound}/ ({', '.join(service.maps)}; API docs at /docs; "
             "Ctrl-C to stop)")
    server.run(sockets=[sock])


def listening_socket(host: str, port: int) -> socket.socket:
    """A socket bound to `host`:`port` (0: a free port), so the real port is known up front."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise EpgError(f"cannot listen on {host}:{port} ({exc.strerror or exc})") from None
    return sock


class ServerThread:
    """The real server (uvicorn) in a background thread on `host` and a free port (0) or
    `port`; `url` once started; `stop()` (or leaving the `with` block) shuts it down."""

    def __init__(self, service: MapService, host: str = DEFAULT_HOST, port: int = 0,
                 token: str | None = None, max_upload_mb: float = DEFAULT_MAX_UPLOAD_MB,
                 log_level: str = "warning", start_timeout_s: float = 60.0) -> None:
        import uvicorn

        self.service = service
        self.server = uvicorn.Server(_config(service, host, port, token, max_upload_mb, log_level))
        self.thread = threading.Thread(target=self.server.run, name="epg-serve", daemon=True)
        self.thread.start()
        deadline = time.monotonic() + start_timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise EpgError(f"the server did not start on {host}:{port}")
            time.sleep(0.02)
        sock = self.server.servers[0].sockets[0]
        self.host, self.port = sock.getsockname()[:2]
        self.url = f"http://{self.host}:{self.port}"

    def stop(self, timeout_s: float = 30.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout_s)

    def __enter__(self) -> ServerThread:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.stop()
