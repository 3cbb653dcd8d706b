"""`epg live DATASET|BAG --to URL --map NAME`: replay a recorded dataset or ROS bag into a
running `epg serve --live-dir` as a live robot would: the map is created if it does not exist
(its encoders; a VLAD localization encoder needs --vocab from `epg fit-vocab`), each frame is
sent at its recorded time (--rate 2: twice as fast; 0: as fast as the server accepts), the
ingest lag is printed as it goes, and the command exits 0 once every frame is acknowledged and
encoded. The wire protocol is documented in docs/format.md ("Live maps")."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_quiet,
    add_reader_options,
    float_in,
    frame_range,
    http_url,
    non_negative_float,
    reader_options,
)
from epg.data.detect import FORMATS
from epg.geometry.points import SCENE_CLOUD_VOXEL_M, VOXEL_RANGE


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("live", help="stream a dataset or bag into a live map on a server",
                       description=__doc__)
    p.add_argument("dataset", type=Path, metavar="DATASET|BAG")
    p.add_argument("--to", required=True, type=http_url, metavar="URL",
                   help="the server, e.g. http://127.0.0.1:8765")
    p.add_argument("--map", required=True, metavar="NAME", help="the live map's name")
    p.add_argument("--semantic", metavar="NAME", help="semantic encoder of a new map (default: epg build's)")
    p.add_argument("--localization", metavar="NAME", help="localization encoder of a new map")
    p.add_argument("--vocab", type=Path, metavar="FILE", help="fitted vocabulary and PCA (epg fit-vocab)")
    p.add_argument("--environment", metavar="NAME",
                   help="environment preset of a new map (default: the dataset's)")
    p.add_argument("--scene-cloud", type=float_in(*VOXEL_RANGE), nargs="?", const=SCENE_CLOUD_VOXEL_M,
                   default=None, metavar="VOXEL",
                   help="a new map fuses its nodes' depth into a scene cloud when compacted (ICP "
                        f"re-localization, cloud-verified alignment; voxel {SCENE_CLOUD_VOXEL_M:g} m)")
    p.add_argument("--close-loops", action="store_true",
                   help="a new map closes its loops as it grows (each compaction; docs/design.md section 29)")
    p.add_argument("--rate", type=non_negative_float(1000.0), default=1.0,
                   help="replay speed: 1 = recorded rate, 0 = as fast as accepted (1)")
    p.add_argument("--token", metavar="TOKEN", help="bearer token of the server")
    p.add_argument("--format", default="auto", choices=["auto", *FORMATS])
    p.add_argument("--frames", type=frame_range, metavar="A:B")
    add_quiet(p)
    add_reader_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    from epg.serve.client import stream_dataset

    def log(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    report = stream_dataset(args.dataset, args.to, args.map, args.semantic, args.localization, args.vocab,
                            args.environment, args.rate, args.token, args.format, args.frames,
                            reader_options(args), log=log, scene_cloud=args.scene_cloud,
                            close_loops=args.close_loops)
    status = report.last_status
    print(f"streamed {report.acknowledged}/{report.frames} frames to '{args.map}' in {report.seconds:.1f} s: "
          f"{report.nodes} nodes; largest ingest lag {report.max_lag_s:.2f} s; node-visible latency p50 "
          f"{status.get('visible_p50_s')} s, p95 {status.get('visible_p95_s')} s", file=sys.stderr)
    return 0 if report.acknowledged == report.frames else 1
