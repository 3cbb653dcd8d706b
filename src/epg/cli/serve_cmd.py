"""`epg serve MAP.epg [NAME=MAP2.epg ...]`: keep maps warm behind an HTTP JSON API and a web app.

Each map and its encoders load once (read into memory); a query then takes milliseconds. A map
file changed under the server is not used until reloaded: /api/maps says `stale`, and POST
/api/maps/NAME/reload or SIGHUP (`kill -HUP PID`: every changed map) loads it, or keeps the
loaded map when the new file is bad. The API (OpenAPI at
/openapi.json, docs at /docs) answers with the same JSON as `epg query/ask/navigate/locate/info
--json`; the web app at / asks, shows "which one?" and draws the route. Listens on 127.0.0.1
unless --host says otherwise, and then only with a token (or --no-auth): --token TOKEN,
--token-file FILE (its one line), or the environment's EPG_TOKEN, which unlike a flag's value
other users cannot read in `ps`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import add_device, count, port_number, positive_float, settings_from_args
from epg.errors import EpgError
from epg.serve.settings import LIVE_FSYNC, LOG_LEVELS, TOKEN_ENV, ServeSettings, chosen_token

DEFAULTS = ServeSettings()


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("serve", help="HTTP API and web app on warm maps", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("maps", nargs="*", metavar="[NAME=]MAP.epg",
                   help="maps to serve; a map's name is its file stem unless given as NAME=PATH")
    p.add_argument("--live-dir", type=Path, metavar="DIR", default=DEFAULTS.live_dir,
                   help="live maps are created (POST /api/maps), journalled and compacted here; every "
                        "map in DIR is served live (see 'epg live')")
    p.add_argument("--fsync", choices=LIVE_FSYNC, default=DEFAULTS.fsync,
                   help="live journal: fsync every request before its answer (batch), or every 0.2 s "
                        "(interval: a crash loses at most that window)")
    p.add_argument("--host", default=DEFAULTS.host,
                   help=f"address to listen on ({DEFAULTS.host}: this machine only)")
    p.add_argument("--port", type=port_number, default=DEFAULTS.port,
                   help=f"port ({DEFAULTS.port}; 0 picks a free one)")
    p.add_argument("--token", metavar="TOKEN", default=DEFAULTS.token,
                   help="require 'Authorization: Bearer TOKEN' on every /api call (needed off loopback); "
                        f"visible in 'ps': prefer --token-file or ${TOKEN_ENV}")
    p.add_argument("--token-file", type=Path, metavar="FILE", default=None,
                   help=f"read the token from FILE (one line); without either flag ${TOKEN_ENV} is the token")
    p.add_argument("--no-auth", action="store_true",
                   help="allow a non-loopback --host without a token (anyone who reaches it can query)")
    p.add_argument("--max-upload-mb", type=positive_float(4096.0), default=DEFAULTS.max_upload_mb,
                   metavar="MB",
                   help=f"largest request body, e.g. an uploaded image ({DEFAULTS.max_upload_mb:g})")
    p.add_argument("--header-timeout", dest="header_timeout_s", type=positive_float(3600.0),
                   default=DEFAULTS.header_timeout_s, metavar="S",
                   help=f"seconds a request's headers may take to arrive ({DEFAULTS.header_timeout_s:g})")
    p.add_argument("--body-timeout", dest="body_timeout_s", type=positive_float(3600.0),
                   default=DEFAULTS.body_timeout_s, metavar="S",
                   help=f"seconds a request's body may take to arrive whole ({DEFAULTS.body_timeout_s:g})")
    p.add_argument("--max-client-connections", type=count(1, 100_000), metavar="N",
                   default=DEFAULTS.max_client_connections,
                   help=f"connections one client address may hold ({DEFAULTS.max_client_connections})")
    add_device(p)
    p.add_argument("--threads", type=count(0, 256), default=DEFAULTS.threads,
                   help=f"torch and ONNX Runtime threads per encoder call ({DEFAULTS.threads}: a request "
                        "per core; 0: their defaults)")
    p.add_argument("--log-level", default=DEFAULTS.log_level, choices=LOG_LEVELS,
                   help=f"log level ({DEFAULTS.log_level})")
    return p


def run(args: argparse.Namespace) -> int:
    if not args.maps and args.live_dir is None:
        raise EpgError("give maps to serve, or --live-dir DIR")
    try:
        from epg.serve.server import serve
        from epg.serve.service import parse_map_specs
    except ImportError as exc:
        raise EpgError(f"epg serve needs FastAPI and uvicorn: pip install 'epg[serve]' ({exc.name} is "
                       "missing)") from None
    from epg.cli.main import finish_on_terminate

    settings = settings_from_args(ServeSettings, args, threads=args.threads or None,
                                  token=chosen_token(args.token, args.token_file, args.no_auth))
    try:
        with finish_on_terminate("compacting the live maps"):
            serve(parse_map_specs(args.maps), settings, announce=lambda line: print(line, flush=True))
    except KeyboardInterrupt:  # uvicorn shut down cleanly, then re-raised Ctrl-C / SIGTERM
        print("epg serve: stopped", file=sys.stderr)
    return 0
