"""`epg fit-vocab DATASET -o vocab.safetensors`: fit a VLAD vocabulary once, reuse it in builds
(`epg build --vocab`), e.g. a domain vocabulary for many maps of similar places."""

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
    frame_range,
    reader_options,
)
from epg.data.detect import FORMATS
from epg.mapping import vocab


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("fit-vocab", help="fit a VLAD vocabulary on a dataset", description=__doc__)
    p.add_argument("datasets", nargs="+", type=Path, metavar="DATASET")
    add_output(p, "VOCAB.safetensors")
    p.add_argument("--format", default="auto", choices=["auto", *FORMATS])
    p.add_argument("--frames", type=frame_range, metavar="A:B")
    p.add_argument("--localization", default="effnet-vlad", metavar="NAME",
                   help="a VLAD encoder (effnet-vlad, rootsift-vlad, dinov2-vlad)")
    p.add_argument("--images", type=count(1, 100_000), default=200, help="frames sampled evenly (200)")
    add_device(p)
    add_quiet(p)
    add_reader_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    vocab.main(args.datasets, args.output, args.localization, args.images, args.frames, args.format,
               args.device, log=None if args.quiet else lambda m: print(m, file=sys.stderr),
               reader_options=reader_options(args))
    print(f"wrote {args.output}", file=sys.stderr)
    return 0
