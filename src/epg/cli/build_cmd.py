"""`epg build DATASET... -o MAP.epg`: sample a sequence's poses on the 5-D grid and encode the nodes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import add_device, add_flags, add_output, add_quiet, add_reader_options, settings_from_args
from epg.graph.epg import EmbeddingPoseGraph
from epg.mapping import build
from epg.mapping.build import BuildSettings
from epg.tasks.verdict import Thresholds, calibrate_and_store

GRID_FLAGS = ("environment", "dl", "dtheta_deg", "dphi_deg", "up", "scale", "min_revisit_s", "policy")
"""The `BuildSettings` that decide the grid and which frames become nodes."""


def add_grid_flags(p: argparse.ArgumentParser) -> None:
    """The flags that decide the grid and which frames become nodes (`BuildSettings`)."""
    add_flags(p, BuildSettings, *GRID_FLAGS)


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The flags of `epg build`: every `BuildSettings` field with a flag, declared there."""
    p = sub.add_parser("build", help="build a map from posed image sequences",
                       description=__doc__)
    p.add_argument("datasets", nargs="+", type=Path, metavar="DATASET",
                   help="dataset folder(s); several make one map")
    add_output(p, "MAP.epg")
    add_flags(p, BuildSettings, "format", "frames", "offsets")
    add_grid_flags(p)
    add_flags(p, BuildSettings, "semantic", "localization", "allow_download", "scene_cloud", "thumbnails",
              "vocab")
    add_device(p)
    add_flags(p, BuildSettings, "batch_size", "codec", "keep_fp16", "ray", "ray_workers")
    p.add_argument("--close-loops", action="store_true",
                   help="then close the map's loops from its embeddings (as 'epg loops'; needs depth)")
    add_quiet(p)
    add_reader_options(p)
    return p


def held_out_note(frames: int) -> str:
    return f", and {frames} held-out frames for the known/unknown thresholds" if frames else ""


def run(args: argparse.Namespace) -> int:
    def log(message: str) -> None:
        if not args.quiet or message.startswith("warning:"):
            print(message, file=sys.stderr)

    thresholds: list[Thresholds] = []

    def store_verdict(graph: EmbeddingPoseGraph) -> None:
        thresholds.append(calibrate_and_store(graph))

    settings = settings_from_args(BuildSettings, args)
    result = build.main(args.datasets, args.output, settings, progress=not args.quiet, log=log,
                        info=log, before_save=store_verdict)
    graph, report = result.graph, result.report
    if thresholds:
        for line in thresholds[0].report():
            log(line)
    stats = graph.build["stats"]
    timing = ", ".join(f"{m} {report.encode_s[m]:.1f} s" for m in report.encode_s)
    fraction = stats["frames_encoded"] / max(stats["frames_seen"], 1)
    print(f"wrote {args.output}: {len(graph)} nodes from {stats['frames_seen']} frames "
          f"(encoded {stats['frames_encoded']}, {fraction:.1%}"
          f"{held_out_note(stats.get('frames_encoded_held_out', 0))}); "
          f"node table {graph.node_table_bytes() / 1e6:.2f} MB; "
          f"pose pass {report.pose_pass_s:.2f} s{', encoders ' + timing if timing else ''}; "
          f"total {report.total_s:.1f} s", file=sys.stderr)
    if args.close_loops:
        from epg.cli.loops_cmd import summary
        from epg.graph.storage import save_map
        from epg.mapping.correct import reachable_sources
        from epg.tasks.loops import close_loops

        closed, loops = close_loops(graph, reachable_sources(graph))
        save_map(closed, args.output)
        print(f"wrote {args.output}: {summary(loops)}", file=sys.stderr)
    return 0
