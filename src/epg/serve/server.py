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
import contextlib
import ipaddress
import json
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

from epg.encoders.runtime import set_onnx_threads
from epg.errors import EpgError
from epg.serve.app import DEFAULT_BODY_TIMEOUT_S, DEFAULT_MAX_UPLOAD_MB, create_app
from epg.serve.service import MapService
from epg.serve.settings import ServeSettings

DEFAULT_HEADER_TIMEOUT_S = ServeSettings.header_timeout_s
DEFAULT_MAX_CLIENT_CONNECTIONS = ServeSettings.max_client_connections
DEFAULT_MAX_CONNECTIONS = 1024
"""Connections of all clients. At the cap a new connection evicts the oldest one still waiting
for its headers (a slow client), so that slow clients cannot lock new ones out; only when
every connection is busy with a request is the new one answered 503."""
KEEP_ALIVE_S = 30


def set_encoder_threads(threads: int) -> None:
    """Threads of each encoder call: torch's and ONNX Runtime's."""
    if threads < 1:
        raise EpgError(f"--threads must be at least 1, got {threads}")
    set_onnx_threads(threads)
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


def no_delay(transport: asyncio.BaseTransport) -> None:
    """Send each write at once (TCP_NODELAY). asyncio sets it only on sockets whose protocol
    number is IPPROTO_TCP, and a socket made without one has 0: Nagle's algorithm then held a
    response's body until the client acknowledged its headers, 40 ms of every request
    (docs/design.md section 23)."""
    sock = transport.get_extra_info("socket")
    if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


@dataclass
class ConnectionGuard:
    """One server's connection limits, its counts and the responses it refuses with: at most
    `max_client_connections` per client address and `max_connections` in all, headers within
    `header_timeout_s`. The protocol instances of one server share one guard."""

    header_timeout_s: float
    max_client_connections: int
    max_connections: int
    per_client: Counter[str] = field(default_factory=Counter)
    waiting: dict[Any, None] = field(default_factory=dict)
    """Connections waiting for a request's headers, oldest first."""
    too_many: bytes = field(init=False)
    too_slow: bytes = field(init=False)
    evicted: bytes = field(init=False)
    full: bytes = field(init=False)

    def __post_init__(self) -> None:
        if not self.header_timeout_s > 0:
            raise EpgError(f"the header timeout must be positive, got {self.header_timeout_s}")
        if self.max_client_connections < 1:
            raise EpgError("the per-client connection limit must be at least 1, got "
                           f"{self.max_client_connections}")
        if self.max_connections < 1:
            raise EpgError(f"the connection limit must be at least 1, got {self.max_connections}")
        self.too_many = _raw_response(503, "Service Unavailable", "this client already has "
                                      f"{self.max_client_connections} connections open; close some "
                                      "and retry")
        self.too_slow = _raw_response(408, "Request Timeout", "the request headers did not arrive "
                                      f"within {self.header_timeout_s:g} s")
        self.evicted = _raw_response(503, "Service Unavailable", "the server is at its connection "
                                     "limit and this connection had sent no request; retry")
        self.full = _raw_response(503, "Service Unavailable", f"the server has {self.max_connections} "
                                  "connections busy with requests; retry")

    def admit(self, key: str | None, open_connections: int) -> bytes | None:
        """None when a new connection from client `key` (None: unknown) may stay, counted, else
        the response refusing it. At the cap the oldest connection waiting for its headers is
        dropped to make room; only when none waits is the new one refused."""
        if key is not None and self.per_client[key] >= self.max_client_connections:
            return self.too_many
        if open_connections >= self.max_connections:
            if not self.waiting:
                return self.full
            next(iter(self.waiting))._drop(self.evicted)
        if key is not None:
            self.per_client[key] += 1
        return None

    def release(self, key: str | None) -> None:
        """A counted connection of client `key` closed."""
        if key is not None:
            self.per_client[key] -= 1
            if self.per_client[key] <= 0:
                del self.per_client[key]


def guarded_protocol(header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
                     max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS,
                     max_connections: int = DEFAULT_MAX_CONNECTIONS) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol with a header deadline (408 and close when a request's headers
    are not complete `header_timeout_s` after connecting or after its first byte), at most
    `max_client_connections` per client address (503 and close beyond) and `max_connections`
    in all (the oldest connection waiting for headers makes room). One class per server: the
    counts are the class's (its `ConnectionGuard`)."""
    return _guarded_h11(ConnectionGuard(header_timeout_s, max_client_connections, max_connections))


def client_address(transport: asyncio.BaseTransport) -> str | None:
    """The peer's address a connection counts against (None when the transport has none)."""
    peer = transport.get_extra_info("peername")
    return str(peer[0]) if isinstance(peer, tuple) and peer else None


def _guarded_h11(guard: ConnectionGuard) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol, its connections admitted, timed and dropped by `guard`."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        _refused = False
        _client_key: str | None = None
        _header_timer: asyncio.TimerHandle | None = None
        _cycle_at_arm: Any = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            no_delay(transport)
            key = client_address(transport)
            refusal = guard.admit(key, len(self.connections))
            if refusal is not None:
                self._refused = True
                transport.write(refusal)
                transport.close()
                return
            self._client_key = key
            super().connection_made(transport)
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._refused:
                return
            self._cancel_header_timer()
            guard.release(self._client_key)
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

        def _arm_header_timer(self) -> None:
            self._cycle_at_arm = self.cycle
            self._header_timer = self.loop.call_later(guard.header_timeout_s, self._drop, guard.too_slow)
            guard.waiting[self] = None

        def _cancel_header_timer(self) -> None:
            guard.waiting.pop(self, None)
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


def serve(maps: Mapping[str, str | Path], settings: ServeSettings | None = None, announce: Any = print,
          **overrides: Any) -> None:
    """Load `maps` ({name: path}) and answer until Ctrl-C under `settings` (`overrides`
    replace single fields); SIGHUP reloads the maps whose files changed. With `live_dir`, live
    maps are created, journalled and (when the server stops: Ctrl-C or SIGTERM alike, even one
    that comes before it listens) compacted there; then KeyboardInterrupt."""
    s = replace(settings or ServeSettings(), **overrides)
    check_exposure(s.host, s.token, s.no_auth)
    if s.threads is not None:
        set_encoder_threads(s.threads)
    live_options: dict[str, Any] = {"fsync": s.fsync} if s.live_dir is not None else {}
    service = MapService(maps, device=s.device, live_dir=s.live_dir, map_memory=s.map_memory,
                         read_whole_max_mb=s.read_whole_max_mb, copy_dir=s.copy_dir, **live_options)
    try:
        server = _stopped_by_signal()(_config(service, s.host, s.port, s.token, s.max_upload_mb, s.log_level,
                                              s.header_timeout_s, s.body_timeout_s, s.max_client_connections))
        sock = listening_socket(s.host, s.port)
        reload_on_hangup(service, lambda line: print(line, file=sys.stderr, flush=True))
        live = f"; live maps in {s.live_dir}" if s.live_dir is not None else ""
        served = ", ".join(service.maps) or "no map yet"
        announce(f"epg serve: http://{s.host}:{sock.getsockname()[1]}/ ({served}{live}; API docs at /docs; "
                 "Ctrl-C to stop, SIGHUP reloads changed maps)")
        server.run(sockets=[sock])
    finally:
        service.close()
    if server.stopped_by is not None:
        raise KeyboardInterrupt


def _stopped_by_signal() -> type[Any]:
    import uvicorn

    class StoppedBySignal(uvicorn.Server):
        """uvicorn's server that, stopped by SIGINT or SIGTERM, does not raise the signal again
        once it has shut down (uvicorn >= 0.29 does: under SIGTERM's handler that ended the
        process before `serve` compacted the live maps, docs/design.md section 25); `serve`
        raises KeyboardInterrupt after its cleanup instead, for both signals alike."""

        stopped_by: int | None = None

        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            super().handle_exit(sig, frame)
            self.stopped_by = sig
            getattr(self, "_captured_signals", []).clear()

    return StoppedBySignal


LISTEN_BACKLOG = 2048
"""uvicorn's own default backlog, given before uvicorn listens again on the socket."""


def listening_socket(host: str, port: int) -> socket.socket:
    """A socket bound to `host`:`port` (0: a free port) and listening, so the real port is
    known up front and a client that connects as soon as it is announced waits in the backlog
    until uvicorn, still starting, accepts (it was refused before)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(LISTEN_BACKLOG)
    except OSError as exc:
        sock.close()
        raise EpgError(f"cannot listen on {host}:{port} ({exc.strerror or exc})") from None
    return sock


class ServerThread:
    """The real server (uvicorn) in a background thread on `host` and a free port (0) or
    `port`; `url` once started; `stop()` (or leaving the `with` block) shuts it down."""

    def __init__(self, service: MapService, host: str = ServeSettings.host, port: int = 0,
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
