"""`epg fit-vocab DATASET -o vocab.safetensors`: fit a VLAD vocabulary once, reuse it in builds
(`epg build --vocab`), e.g. a domain vocabulary for many maps of similar places."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from epg.cli.args import frame_range, output_path
from epg.data.detect import FORMATS, detect_format, open_sequence
from epg.encoders.base import create_encoder
from epg.errors import EpgError
from epg.mapping.builder import image_batches


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("fit-vocab", help="fit a VLAD vocabulary on a dataset", description=__doc__)
    p.add_argument("datasets", nargs="+", type=Path, metavar="DATASET")
    p.add_argument("-o", "--output", required=True, type=output_path, metavar="VOCAB.safetensors")
    p.add_argument("--format", default="auto", choices=["auto", *FORMATS])
    p.add_argument("--frames", type=frame_range, metavar="A:B")
    p.add_argument("--localization", default="effnet-vlad", metavar="NAME",
                   help="a VLAD encoder (effnet-vlad, rootsift-vlad, dinov2-vlad)")
    p.add_argument("--images", type=int, default=200, help="frames sampled evenly (200)")
    p.add_argument("--device", default=None)
    return p


def run(args: argparse.Namespace) -> int:
    encoder = create_encoder(args.localization, **({"device": args.device} if args.device else {}))
    if not hasattr(encoder, "save_vocabulary") or not encoder.needs_prior_fit:
        raise EpgError(f"encoder '{args.localization}' has no vocabulary to fit")
    loaders = []
    for path in args.datasets:
        sequence = open_sequence(path, detect_format(path) if args.format == "auto" else args.format)
        loaders += [sequence.frame(int(i)).image for i in sequence.pose_table().select(args.frames).indices]
    if not loaders:
        raise EpgError("no frames with poses in the given datasets")
    rows = np.unique(np.linspace(0, len(loaders) - 1, min(args.images, len(loaders))).astype(int))
    images = [im for batch in image_batches([loaders[r] for r in rows], 16) for im in batch]
    print(f"fitting the {encoder.name} vocabulary on {len(images)} frames", file=sys.stderr)
    encoder.fit_prior(images)
    encoder.save_vocabulary(args.output)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0
