"""`epg world generate`: write a synthetic multi-room RGB-D world (two walks, mesh, labels)."""

from __future__ import annotations

import argparse
from typing import Any

from epg.cli.args import count, output_folder, print_json

GENERATE_DESCRIPTION = (
    "Render a synthetic multi-room indoor world offscreen (moderngl + EGL, works on a CPU) and "
    "write it as two posed RGB-D walks in epg's folder layout: OUT/walk1 (the map walk) and "
    "OUT/walk2 (a different route for re-localization queries), plus OUT/mesh.ply, "
    "OUT/labels.json and OUT/world.json. The same photo (a cat) hangs in two rooms. "
    "Deterministic for a seed.")


MAX_FRAMES = 100_000
"""Frames per walk at most (about 55 minutes at 30 Hz)."""


def add_generate_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `epg world generate`."""
    import epg.world as g

    parser.add_argument("-o", "--output", required=True, type=output_folder, metavar="DIR",
                        help="folder to create (must not exist, see --overwrite)")
    parser.add_argument("--seed", type=count(0, 2**32 - 1), default=g.DEFAULT_SEED,
                        help="random seed (default %(default)s)")
    parser.add_argument("--rooms", type=count(1, g.MAX_ROOMS), default=g.DEFAULT_ROOMS,
                        help="number of rooms: a row up to 3, then a grid (default %(default)s)")
    parser.add_argument("--frames", type=count(1, MAX_FRAMES), default=g.DEFAULT_FRAMES,
                        help="frames per walk at 30 Hz (default %(default)s)")
    parser.add_argument("--width", type=count(16, 4096), default=g.DEFAULT_WIDTH,
                        help="image width in pixels (default %(default)s)")
    parser.add_argument("--height", type=count(16, 4096), default=g.DEFAULT_HEIGHT,
                        help="image height in pixels (default %(default)s)")
    parser.add_argument("--image-format", choices=("jpg", "png"), default="jpg",
                        help="colour image format (default %(default)s)")
    parser.add_argument("--jpeg-quality", type=count(1, 100),
                        default=g.DEFAULT_JPEG_QUALITY, help="JPEG quality (default %(default)s)")
    parser.add_argument("--no-ceiling", action="store_true", help="leave the rooms open above")
    parser.add_argument("--moved-objects", type=count(0, 100), default=0, metavar="N",
                        help="N pieces of furniture stand elsewhere during walk2 (a changed place)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace DIR if it holds an earlier generated world")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser("world", help="synthetic RGB-D worlds",
                                   description="Synthetic RGB-D worlds for demos and tests.")
    sub = parser.add_subparsers(dest="world_command", metavar="SUBCOMMAND", required=True)
    generate = sub.add_parser("generate", help="render a multi-room world with two walks",
                              description=GENERATE_DESCRIPTION)
    add_generate_arguments(generate)
    return parser


def run_generate(args: argparse.Namespace, isolate: bool = True) -> int:
    """Generate the world and print a JSON summary on stdout (rendered in a child process
    unless `isolate` is False, see `generate_world`)."""
    from epg.world.generate import generate_world

    info = generate_world(args.output, seed=args.seed, rooms=args.rooms, frames=args.frames,
                          width=args.width, height=args.height, image_format=args.image_format,
                          jpeg_quality=args.jpeg_quality, ceiling=not args.no_ceiling,
                          overwrite=args.overwrite, progress=not args.quiet, isolate=isolate,
                          moved_objects=args.moved_objects)
    print_json({"world": str(info.path), "walks": {k: str(v) for k, v in info.walks.items()},
                "seed": info.seed, "rooms": info.rooms, "frames_per_walk": info.frames,
                "size": [info.width, info.height], "timings": info.timings})
    return 0


def run(args: argparse.Namespace) -> int:
    if args.world_command == "generate":
        return run_generate(args)
    raise AssertionError(f"unknown world command {args.world_command}")
