"""Running the API: `serve(...)` in the foreground (what `epg serve` does) or `ServerThread`
in the background (tests, benchmarks, notebooks), both with uvicorn.

Safe by default: a loopback address needs nothing; any other address needs a token (bearer
on every /api call) or an explicit `no_auth`, else `check_exposure` refuses.

Slow or greedy clients cannot hold the server: a connection must finish a request's headers
within `header_timeout_s` of its first byte (or of connecting), its body within
`body_timeout_s` (`app.BodyDeadline`), one client address holds at most
`max_client_connections` connections (more are answered 503 and closed at once), and at
DEFAULT_MAX_CONNECTIONS a new connection evicts the oldest one still waiting for headers.
uvicorn has no header timeout and counts waiting connections against `limit_concurrency` (300
connections that never sent headers made every request a 503), so `guarded_protocol` does
this on uvicorn's h11 protocol (h11 always: the same protocol wherever epg runs; its cost is
microseconds beside a query's milliseconds).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from epg.errors import EpgError
from epg.serve.app import DEFAULT_BODY_TIMEOUT_S, DEFAULT_MAX_UPLOAD_MB, create_app
from epg.serve.service import MapService

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
DEFAULT_HEADER_TIMEOUT_S = 10.0
"""A request's headers must arrive within this time (a browser sends them in one packet)."""
DEFAULT_MAX_CLIENT_CONNECTIONS = 64
"""Connections one client address may hold (a browser opens about 6 per host; a script's
connection pool often 10-100)."""
DEFAULT_MAX_CONNECTIONS = 1024
"""Connections of all clients. At the cap a new connection evicts the oldest one still waiting
for its headers (a slow client), so that slow clients cannot lock new ones out; only when
every connection is busy with a request is the new one answered 503."""
KEEP_ALIVE_S = 30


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


def _raw_response(status: int, reason: str, message: str) -> bytes:
    """A whole HTTP/1.1 response with a one-line JSON error, for a connection about to close."""
    body = json.dumps({"error": message}).encode()
    head = (f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n\r\n")
    return head.encode() + body


def guarded_protocol(header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
                     max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS,
                     max_connections: int = DEFAULT_MAX_CONNECTIONS) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol with a header deadline (408 and close when a request's headers
    are not complete `header_timeout_s` after connecting or after its first byte), at most
    `max_client_connections` per client address (503 and close beyond) and `max_connections`
    in all (the oldest connection waiting for headers makes room). One class per server: the
    counts are the class's."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    if not header_timeout_s > 0:
        raise EpgError(f"the header timeout must be positive, got {header_timeout_s}")
    if max_client_connections < 1:
        raise EpgError(f"the per-client connection limit must be at least 1, got {max_client_connections}")
    if max_connections < 1:
        raise EpgError(f"the connection limit must be at least 1, got {max_connections}")
    per_client: Counter[str] = Counter()
    waiting: dict[Any, None] = {}
    """Connections waiting for a request's headers, oldest first."""
    too_many = _raw_response(503, "Service Unavailable", f"this client already has {max_client_connections} "
                             "connections open; close some and retry")
    too_slow = _raw_response(408, "Request Timeout", f"the request headers did not arrive within "
                             f"{header_timeout_s:g} s")
    evicted = _raw_response(503, "Service Unavailable", "the server is at its connection limit and this "
                            "connection had sent no request; retry")
    full = _raw_response(503, "Service Unavailable", f"the server has {max_connections} connections busy "
                         "with requests; retry")

    class GuardedH11Protocol(H11Protocol):
        _refused = False
        _client_key: str | None = None
        _header_timer: asyncio.TimerHandle | None = None
        _cycle_at_arm: Any = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            peer = transport.get_extra_info("peername")
            key = str(peer[0]) if isinstance(peer, tuple) and peer else None
            if key is not None and per_client[key] >= max_client_connections:
                self._refuse(transport, too_many)
                return
            if len(self.connections) >= max_connections:
                if not waiting:
                    self._refuse(transport, full)
                    return
                next(iter(waiting))._drop(evicted)
            if key is not None:
                per_client[key] += 1
                self._client_key = key
            super().connection_made(transport)
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:
                return
            self._cancel_header_timer()
            key = self._client_key
            if key is not None:
                per_client[key] -= 1
                if per_client[key] <= 0:
                    del per_client[key]
                self._client_key = None
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            if self._refused:
                return
            if self._header_timer is None and (self.cycle is None or self.cycle.response_complete):
                self._arm_header_timer()
            super().data_received(data)
            if self._header_timer is not None and self.cycle is not self._cycle_at_arm:
                self._cancel_header_timer()

        def _refuse(self, transport: asyncio.Transport, response: bytes) -> None:
            self._refused = True
            transport.write(response)
            transport.close()

        def _arm_header_timer(self) -> None:
            self._cycle_at_arm = self.cycle
            self._header_timer = self.loop.call_later(header_timeout_s, self._drop, too_slow)
            waiting[self] = None

        def _cancel_header_timer(self) -> None:
            waiting.pop(self, None)
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _drop(self, response: bytes) -> None:
            """Answer `response` and close (a connection waiting for its headers)."""
            self._cancel_header_timer()
            self.connections.discard(self)
            if not self.transport.is_closing():
                self.transport.write(response)
                self.transport.close()

    return GuardedH11Protocol


def _config(service: MapService, host: str, port: int, token: str | None, max_upload_mb: float,
            log_level: str, header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
            body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
            max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS,
            max_connections: int = DEFAULT_MAX_CONNECTIONS) -> Any:
    import uvicorn

    app = create_app(service, token=token, max_upload_mb=max_upload_mb, body_timeout_s=body_timeout_s)
    return uvicorn.Config(app, host=host, port=port, log_level=log_level, access_log=False,
                          server_header=False, timeout_keep_alive=KEEP_ALIVE_S,
                          http=guarded_protocol(header_timeout_s, max_client_connections, max_connections))


def reload_on_hangup(service: MapService, report: Any) -> None:
    """SIGHUP reloads every map whose file changed (in a thread: loading takes seconds and the
    signal arrives on the event loop's thread); `report` gets one line per map."""
    if not hasattr(signal, "SIGHUP"):
        return

    def reload() -> None:
        for name, result in service.reload_changed().items():
            report(f"epg serve: SIGHUP: map '{name}' {result}")

    def handle(signum: int, frame: FrameType | None) -> None:
        threading.Thread(target=reload, name="epg-reload", daemon=True).start()

    signal.signal(signal.SIGHUP, handle)


def serve(maps: Mapping[str, str | Path], host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
          token: str | None = None, no_auth: bool = False, max_upload_mb: float = DEFAULT_MAX_UPLOAD_MB,
          device: str | None = None, log_level: str = "warning", announce: Any = print,
          threads: int | None = DEFAULT_THREADS, header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
          body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
          max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS) -> None:
    """Load `maps` ({name: path}) and answer until Ctrl-C; SIGHUP reloads the maps whose files
    changed. `threads`: torch threads per encoder call in this process (None: torch's default)."""
    import uvicorn

    check_exposure(host, token, no_auth)
    if threads is not None:
        set_torch_threads(threads)
    service = MapService(maps, device=device)
    server = uvicorn.Server(_config(service, host, port, token, max_upload_mb, log_level, header_timeout_s,
                                    body_timeout_s, max_client_connections))
    sock = listening_socket(host, port)
    bound = sock.getsockname()[1]
    reload_on_hangup(service, lambda line: print(line, file=sys.stderr, flush=True))
    announce(f"epg serve: http://{host}:{bound}/ ({', '.join(service.maps)}; API docs at /docs; "
             "Ctrl-C to stop, SIGHUP reloads changed maps)")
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
                 log_level: str = "warning", start_timeout_s: float = 60.0,
                 header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
                 body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
                 max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS,
                 max_connections: int = DEFAULT_MAX_CONNECTIONS) -> None:
        import uvicorn

        self.service = service
        self.server = uvicorn.Server(_config(service, host, port, token, max_upload_mb, log_level,
                                             header_timeout_s, body_timeout_s, max_client_connections,
                                             max_connections))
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
