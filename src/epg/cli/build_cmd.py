"""`epg build DATASET... -o MAP.epg`: sample a sequence's poses on the 5-D grid and encode the nodes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from epg.cli.args import existing_path, float_list, frame_range, output_path
from epg.data.detect import FORMATS, detect_format, open_sequence
from epg.data.frame import PosedSequence
from epg.encoders.base import Encoder, create_encoder
from epg.errors import EpgError
from epg.geometry.grid import GridConfig
from epg.graph.storage import save_map
from epg.mapping.builder import BuildConfig, SequenceInput, build_map
from epg.mapping.sampler import POLICIES

DEFAULT_SEMANTIC = "none"
DEFAULT_LOCALIZATION = "color-histogram"


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("build", help="build a map from posed image sequences",
                       description=__doc__)
    p.add_argument("datasets", nargs="+", type=Path, metavar="DATASET",
                   help="dataset folder(s); several make one map")
    p.add_argument("-o", "--output", required=True, type=output_path, metavar="MAP.epg")
    p.add_argument("--format", default="auto", choices=["auto", *FORMATS],
                   help="dataset layout (default: detect it)")
    p.add_argument("--frames", type=frame_range, metavar="A:B",
                   help="frame indices A to B-1 of each dataset")
    p.add_argument("--offset", type=float_list(3), action="append", metavar="X,Y,Z",
                   help="world offset of each dataset, in order (repeat per dataset)")
    p.add_argument("--dl", type=float, default=0.4, help="position cell size, metres (0.4)")
    p.add_argument("--dtheta-deg", type=float, default=30.0, help="yaw cell size (30)")
    p.add_argument("--dphi-deg", type=float, default=30.0, help="pitch ring height (30)")
    p.add_argument("--up", type=float_list(3), metavar="X,Y,Z",
                   help="world up vector (default: the dataset's, else 0,0,1)")
    p.add_argument("--min-revisit-s", type=float, default=10.0,
                   help="a cell written less than this ago is not rewritten (10)")
    p.add_argument("--policy", choices=POLICIES, default="latest",
                   help="on a revisit: replace the node (latest) or keep the better-centred")
    p.add_argument("--semantic", default=DEFAULT_SEMANTIC, metavar="NAME",
                   help=f"semantic encoder or 'none' (default {DEFAULT_SEMANTIC})")
    p.add_argument("--localization", default=DEFAULT_LOCALIZATION, metavar="NAME",
                   help=f"localization encoder or 'none' (default {DEFAULT_LOCALIZATION})")
    p.add_argument("--scene-cloud", type=float, nargs="?", const=0.05, default=None, metavar="VOXEL",
                   help="store a scene cloud (dataset mesh, else fused depth; voxel 0.05 m) for ICP "
                        "re-localization and visible-point disambiguation")
    p.add_argument("--vocab", type=existing_path, metavar="VOCAB.safetensors",
                   help="a vocabulary from 'epg fit-vocab' for the localization encoder")
    p.add_argument("--device", default=None, help="torch device for the encoders (auto)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def resolve_up(args: argparse.Namespace, sequences: list[PosedSequence]) -> tuple[
        tuple[float, float, float], str]:
    """The up vector and where it came from (flag, dataset, or the default +z)."""
    if args.up is not None:
        return args.up, "--up"
    ups = [s.up for s in sequences if s.up is not None]
    if not ups:
        return (0.0, 0.0, 1.0), "default; the dataset defines none, set --up"
    if any(not np.allclose(u, ups[0], atol=1e-6) for u in ups):
        raise EpgError("the datasets define different up vectors; pass --up")
    return tuple(float(v) for v in ups[0]), "dataset"  # type: ignore[return-value]


def make_encoders(args: argparse.Namespace) -> dict[str, Encoder]:
    runtime = {k: v for k, v in (("device", args.device),) if v is not None}
    encoders: dict[str, Encoder] = {}
    for modality in ("semantic", "localization"):
        name = getattr(args, modality)
        if name == "none":
            continue
        encoder = create_encoder(name, **runtime)
        if encoder.modality != modality:
            raise EpgError(f"'{name}' is a {encoder.modality} encoder; it cannot be the "
                           f"{modality} one")
        encoders[modality] = encoder
    if args.vocab is not None:
        localization = encoders.get("localization")
        if localization is None or not hasattr(localization, "load_vocabulary"):
            raise EpgError("--vocab needs a VLAD localization encoder", args.vocab)
        localization.load_vocabulary(args.vocab)
    return encoders


def attach_cloud(graph: Any, inputs: list[SequenceInput], voxel: float, log: Any) -> None:
    """Fuse (or read) each sequence's scene cloud in the map world and store it with the map."""
    from epg.data.fusion import scene_cloud_for
    from epg.geometry.points import merge_clouds
    from epg.graph.scene import attach_scene_cloud

    clouds = [scene_cloud_for(i.sequence, voxel=voxel, offset=i.offset, frames=i.frames) for i in inputs]
    cloud = merge_clouds(clouds, voxel if len(clouds) > 1 else None)
    attach_scene_cloud(graph, cloud)
    log(f"scene cloud: {len(cloud.points)} points, {cloud.nbytes / 1e6:.2f} MB")


def run(args: argparse.Namespace) -> int:
    offsets = args.offset or []
    if offsets and len(offsets) != len(args.datasets):
        raise EpgError(f"{len(offsets)} --offset for {len(args.datasets)} datasets")
    opened = []
    for path in args.datasets:
        fmt = detect_format(path) if args.format == "auto" else args.format
        opened.append((path, fmt, open_sequence(path, fmt)))
    up, up_source = resolve_up(args, [sequence for _, _, sequence in opened])
    try:
        grid = GridConfig(args.dl, args.dtheta_deg, args.dphi_deg, up)
        config = BuildConfig(grid=grid, min_revisit_s=args.min_revisit_s, policy=args.policy)
    except ValueError as exc:
        raise EpgError(str(exc)) from None
    encoders = make_encoders(args)

    inputs = []
    for n, (path, fmt, sequence) in enumerate(opened):
        how = "detected" if args.format == "auto" else "given"
        skipped = f", {len(sequence.skipped)} unusable poses skipped" if sequence.skipped else ""
        print(f"dataset {path}: format {fmt} ({how}), {sequence.num_frames} frames{skipped}",
              file=sys.stderr)
        inputs.append(SequenceInput(sequence, name=path.name, frames=args.frames,
                                    offset=offsets[n] if offsets else (0.0, 0.0, 0.0)))
    print(f"grid: dl {grid.dl} m, dtheta {grid.dtheta_deg} deg, dphi {grid.dphi_deg} deg, "
          f"up {tuple(round(v, 4) for v in grid.up)} ({up_source})", file=sys.stderr)
    for modality in ("semantic", "localization"):
        enc = encoders.get(modality)
        used = f"{enc.name} (weights: {enc.weights_source()})" if enc else "none"
        print(f"{modality} encoder: {used}", file=sys.stderr)

    def log(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr)

    graph, report = build_map(inputs, encoders, config, batch_size=args.batch_size,
                              progress=not args.quiet, log=log)
    if args.scene_cloud is not None:
        attach_cloud(graph, inputs, args.scene_cloud, log)
    save_map(graph, args.output)
    stats = graph.build["stats"]
    timing = ", ".join(f"{m} {report.encode_s[m]:.1f} s" for m in report.encode_s)
    fraction = stats["frames_encoded"] / max(stats["frames_seen"], 1)
    print(f"wrote {args.output}: {len(graph)} nodes from {stats['frames_seen']} frames "
          f"(encoded {stats['frames_encoded']}, {fraction:.1%}); "
          f"node table {graph.node_table_bytes() / 1e6:.2f} MB; "
          f"pose pass {report.pose_pass_s:.2f} s{', encoders ' + timing if timing else ''}; "
          f"total {report.total_s:.1f} s", file=sys.stderr)
    return 0
