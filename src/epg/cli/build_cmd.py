"""`epg build DATASET... -o MAP.epg`: sample a sequence's poses on the 5-D grid and encode the nodes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_device,
    add_output,
    add_quiet,
    add_reader_options,
    count,
    existing_path,
    float_in,
    float_list,
    frame_range,
    non_negative_float,
    positive_float,
    reader_options,
    settings_from_args,
)
from epg.data.detect import FORMATS
from epg.geometry.points import SCENE_CLOUD_VOXEL_M, VOXEL_RANGE
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.views import THUMBNAIL_PX, THUMBNAILS_BY_DEFAULT_UP_TO
from epg.mapping import build
from epg.mapping.build import BuildSettings
from epg.mapping.sampler import POLICIES
from epg.presets import ENVIRONMENTS, INDOOR, OUTDOOR
from epg.tasks.verdict import Thresholds, calibrate_and_store

DEFAULTS = BuildSettings()


def add_grid_flags(p: argparse.ArgumentParser) -> None:
    """The flags that decide the grid and which frames become nodes (`BuildSettings`)."""
    p.add_argument("--environment", choices=list(ENVIRONMENTS), default=None,
                   help="grid and vote presets (default: what the dataset declares: KITTI outdoor, "
                        "the others indoor, a folder's camera.json 'environment')")
    p.add_argument("--dl", type=positive_float(), default=None,
                   help=f"position cell size, metres (the environment's: {INDOOR.dl} indoor, "
                        f"{OUTDOOR.dl} outdoor)")
    p.add_argument("--dtheta-deg", type=float_in(0, 180, low_open=True), default=DEFAULTS.dtheta_deg,
                   help=f"yaw cell size ({DEFAULTS.dtheta_deg:g})")
    p.add_argument("--dphi-deg", type=float_in(0, 180, low_open=True), default=DEFAULTS.dphi_deg,
                   help=f"pitch ring height ({DEFAULTS.dphi_deg:g})")
    p.add_argument("--up", type=float_list(3), metavar="X,Y,Z",
                   help="world up vector (default: the dataset's, else 0,0,1)")
    p.add_argument("--scale", type=positive_float(), metavar="METRES_PER_UNIT",
                   help="for poses that are not metric (NeRF, colmap2nerf): metres per pose unit")
    p.add_argument("--min-revisit-s", type=non_negative_float(), default=DEFAULTS.min_revisit_s,
                   help=f"a cell written less than this ago is not rewritten ({DEFAULTS.min_revisit_s:g})")
    p.add_argument("--policy", choices=POLICIES, default=DEFAULTS.policy,
                   help="on a revisit: replace the node (latest) or keep the better-centred")


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The flags of `epg build`.

    Long because each of its two dozen flags is one statement."""
    p = sub.add_parser("build", help="build a map from posed image sequences",
                       description=__doc__)
    p.add_argument("datasets", nargs="+", type=Path, metavar="DATASET",
                   help="dataset folder(s); several make one map")
    add_output(p, "MAP.epg")
    p.add_argument("--format", default=DEFAULTS.format, choices=["auto", *FORMATS],
                   help="dataset layout (default: detect it)")
    p.add_argument("--frames", type=frame_range, metavar="A:B",
                   help="frame indices A to B-1 of each dataset")
    p.add_argument("--offset", dest="offsets", type=float_list(3), action="append", metavar="X,Y,Z",
                   help="world offset of each dataset, in order (repeat per dataset)")
    add_grid_flags(p)
    p.add_argument("--semantic", default=None, metavar="NAME",
                   help="semantic encoder or 'none' (default: clip when its weights are here, "
                        "else conse)")
    p.add_argument("--localization", default=None, metavar="NAME",
                   help="localization encoder or 'none' (default: dinov2-vlad when its weights are "
                        "here, else effnet-vlad)")
    p.add_argument("--allow-download", action="store_true",
                   help="fetch missing weights of the encoders named (clip, dinov2-vlad) first; "
                        "without it the build never downloads")
    p.add_argument("--scene-cloud", type=float_in(*VOXEL_RANGE), nargs="?", const=SCENE_CLOUD_VOXEL_M,
                   default=None, metavar="VOXEL",
                   help="store a scene cloud (dataset mesh, else fused depth) for ICP "
                        f"re-localization and visible-point disambiguation (voxel {SCENE_CLOUD_VOXEL_M:g} m)")
    p.add_argument("--thumbnails", type=count(0, 1024), nargs="?", const=THUMBNAIL_PX,
                   default=DEFAULTS.thumbnails, metavar="PX",
                   help=f"store a JPEG thumbnail of every node (longest side PX, {THUMBNAIL_PX}) so "
                        "the map shows its nodes without its dataset; 0: none (default: on up to "
                        f"{THUMBNAILS_BY_DEFAULT_UP_TO} nodes)")
    p.add_argument("--vocab", type=existing_path, metavar="VOCAB.safetensors",
                   help="a vocabulary from 'epg fit-vocab' for the localization encoder")
    add_device(p)
    p.add_argument("--batch-size", type=count(1, 4096), default=DEFAULTS.batch_size)
    p.add_argument("--codec", default=None, metavar="opqM|pqM",
                   help="store the embeddings as product-quantised codes, M bytes per modality "
                        "(e.g. opq64; see 'epg compress')")
    p.add_argument("--keep-fp16", action="store_true", help="with --codec: keep fp16 beside the codes")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="encode node frames on a Ray cluster (ADDRESS, 'auto' for the cluster "
                        "'ray start' joined, 'local' for one in this process; default: Ray's "
                        "choice); needs pip install 'epg[ray]'")
    p.add_argument("--ray-workers", type=count(1, 4096), default=None, metavar="N",
                   help="encoder actors on Ray (default: one per GPU, else one per CPU)")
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

    settings = settings_from_args(BuildSettings, args, reader_options=reader_options(args))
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
