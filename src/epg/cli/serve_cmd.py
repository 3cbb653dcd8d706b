"""`epg serve MAP.epg [NAME=MAP2.epg ...]`: keep maps warm behind an HTTP JSON API and a web app.

Each map and its encoders load once (read into memory, or a large one memory-mapped from a
private copy: --map-memory); a query then takes milliseconds. A map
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

from epg.cli.args import add_flags, settings_from_args
from epg.errors import EpgError
from epg.serve.settings import TOKEN_ENV, ServeSettings, chosen_token


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The flags of `epg serve`: `ServeSettings`' fields, and the token file beside the token."""
    p = sub.add_parser("serve", help="HTTP API and web app on warm maps", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("maps", nargs="*", metavar="[NAME=]MAP.epg",
                   help="maps to serve; a map's name is its file stem unless given as NAME=PATH")
    add_flags(p, ServeSettings, "live_dir", "fsync", "host", "port", "token")
    p.add_argument("--token-file", type=Path, metavar="FILE", default=None,
                   help=f"read the token from FILE (one line); without either flag ${TOKEN_ENV} is the token")
    add_flags(p, ServeSettings, "no_auth", "max_upload_mb", "header_timeout_s", "body_timeout_s",
              "max_client_connections", "device", "threads", "log_level", "map_memory",
              "read_whole_max_mb", "copy_dir")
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
