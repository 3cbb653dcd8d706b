"""`epg serve MAP.epg [NAME=MAP2.epg ...]`: keep maps warm behind an HTTP JSON API and a web app.

Each map and its encoders load once (read into memory); a query then takes milliseconds. A map
file changed under the server is not used until reloaded: /api/maps says `stale`, and POST
/api/maps/NAME/reload or SIGHUP (`kill -HUP PID`: every changed map) loads it, or keeps the
loaded map when the new file is bad. The API (OpenAPI at
/openapi.json, docs at /docs) answers with the same JSON as `epg query/ask/navigate/locate/info
--json`; the web app at / asks, shows "which one?" and draws the route. Listens on 127.0.0.1
unless --host says otherwise, and then only with --token TOKEN (or --no-auth).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import add_device, count, port_number, positive_float
from epg.errors import EpgError


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("serve", help="HTTP API and web app on warm maps", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("maps", nargs="+", metavar="[NAME=]MAP.epg",
                   help="maps to serve; a map's name is its file stem unless given as NAME=PATH")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1: this machine only)")
    p.add_argument("--port", type=port_number, default=8765, help="port (8765; 0 picks a free one)")
    p.add_argument("--token", metavar="TOKEN",
                   help="require 'Authorization: Bearer TOKEN' on every /api call (needed off loopback)")
    p.add_argument("--no-auth", action="store_true",
                   help="allow a non-loopback --host without a token (anyone who reaches it can query)")
    p.add_argument("--max-upload-mb", type=positive_float(4096.0), default=20.0, metavar="MB",
                   help="largest request body, e.g. an uploaded image (20)")
    p.add_argument("--header-timeout", type=positive_float(3600.0), metavar="S",
                   help="seconds a request's headers may take to arrive (10)")
    p.add_argument("--body-timeout", type=positive_float(3600.0), metavar="S",
                   help="seconds a request's body may take to arrive whole (60)")
    p.add_argument("--max-client-connections", type=count(1, 100_000), metavar="N",
                   help="connections one client address may hold (64)")
    add_device(p)
    p.add_argument("--threads", type=count(1, 256), default=1,
                   help="torch threads per encoder call (1: a request per core; 0: torch's default)")
    p.add_argument("--log-level", default="warning",
                   choices=["critical", "error", "warning", "info", "debug"], help="log level (warning)")
    return p


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.port <= 65535:
        raise EpgError(f"--port must be between 0 and 65535, got {args.port}")
    if not args.max_upload_mb > 0:
        raise EpgError(f"--max-upload-mb must be positive, got {args.max_upload_mb}")
    try:
        from epg.serve.server import check_exposure, serve
        from epg.serve.service import parse_map_specs
    except ImportError as exc:
        raise EpgError(f"epg serve needs FastAPI and uvicorn: pip install 'epg[serve]' ({exc.name} is "
                       "missing)") from None
    check_exposure(args.host, args.token, args.no_auth)
    given = {"header_timeout_s": args.header_timeout, "body_timeout_s": args.body_timeout,
             "max_client_connections": args.max_client_connections}
    limits = {k: v for k, v in given.items() if v is not None}
    try:
        serve(parse_map_specs(args.maps), host=args.host, port=args.port, token=args.token,
              no_auth=args.no_auth, max_upload_mb=args.max_upload_mb, device=args.device,
              log_level=args.log_level, announce=lambda line: print(line, flush=True),
              threads=args.threads or None, **limits)
    except KeyboardInterrupt:  # uvicorn shut down cleanly, then re-raised Ctrl-C / SIGTERM
        print("epg serve: stopped", file=sys.stderr)
    return 0
