"""Options and helpers shared by the commands that query a map (query, ask, navigate)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.cli.args import add_device, add_json, add_k, count, existing_path, output_path
from epg.data.detect import open_sequence
from epg.data.frame import Frame, read_rgb
from epg.errors import EpgError
from epg.graph.storage import load_map
from epg.graph.views import NodeViews
from epg.io.atomic import check_output
from epg.io.images import IMAGE_SUFFIXES, PLOT_SUFFIXES, READABLE_IMAGE_SUFFIXES
from epg.io.text import printable
from epg.tasks.index import DEFAULT_NPROBE, INDEX_KINDS
from epg.tasks.query import MapHit, MapSearch, MultiMapSearch, QueryHit
from epg.viz.sheet import contact_sheet, write_image


def add_search_options(p: argparse.ArgumentParser, several: bool = False) -> None:
    """`several`: the positional `maps` takes one or more map files (multi-map commands)."""
    if several:
        p.add_argument("maps", type=Path, nargs="+", metavar="MAP.epg")
    else:
        p.add_argument("map", type=Path, metavar="MAP.epg")
    add_k(p)
    add_json(p, "the results")
    p.add_argument("--save-grid", type=output_path, metavar="IMAGE",
                   help="write a contact sheet of the result images (.jpg or .png)")
    p.add_argument("--data-root", type=Path, metavar="DIR",
                   help="where the map's dataset lies now, if it moved")
    p.add_argument("--index", choices=INDEX_KINDS, default=None,
                   help="search index (default: the map's re-localization profile, auto)")
    p.add_argument("--nprobe", type=count(1, 1 << 16), default=DEFAULT_NPROBE,
                   help="ivf lists probed per query")
    add_device(p)


def check_search_outputs(args: argparse.Namespace, plot: Path | None = None) -> None:
    """Refuse unwritable --save-grid / --plot targets before any work."""
    maps = getattr(args, "maps", None) or [args.map]
    inputs = [*maps, *([args.image] if getattr(args, "image", None) else [])]
    if args.save_grid:
        check_output(args.save_grid, inputs, IMAGE_SUFFIXES, "contact sheet")
    if plot:
        check_output(plot, inputs, PLOT_SUFFIXES, "plot")


def check_text_argument(text: str, what: str = "a text query",
                        instead: str = "for an image query, pass it as --image PATH") -> None:
    """Refuse words that name a file: `epg query MAP frame.jpg` would search the words
    "frame.jpg". A one-word name ending like an image or a map (.jpg, .png, .epg...), or an
    existing file named with a folder (`photos/IMG_01`), is a one-line error saying what to
    type instead; a bare word that happens to be a file here ("sink") is still words."""
    if any(c.isspace() for c in text):
        return
    path = Path(text)
    suffix = path.suffix.lower()
    try:
        exists = path.is_file()
    except (OSError, ValueError):  # a name too long for a path, or with a NUL
        exists = False
    if suffix == ".epg":
        state = "is a map file" if exists else "names a map file that does not exist"
        raise EpgError(f"'{printable(text)}' {state}, not {what}; the words to look for come after "
                       "the maps")
    if exists and (suffix in READABLE_IMAGE_SUFFIXES or len(path.parts) > 1):
        kind = "an image file" if suffix in READABLE_IMAGE_SUFFIXES else "a file"
        raise EpgError(f"'{printable(text)}' is {kind}, not {what}; {instead}")
    if suffix in READABLE_IMAGE_SUFFIXES:
        raise EpgError(f"'{printable(text)}' looks like an image file name, not {what}, and there is "
                       f"no such file; {instead}")


def open_search(args: argparse.Namespace) -> MapSearch:
    check_search_outputs(args, getattr(args, "plot", None))
    return MapSearch(load_map(args.map), device=args.device, index_kind=args.index, nprobe=args.nprobe,
                     data_root=args.data_root)


def add_frame_options(p: argparse.ArgumentParser) -> None:
    """`--sequence DATASET --frame N`: take the query image (and depth) from a dataset."""
    p.add_argument("--sequence", type=existing_path, metavar="DATASET",
                   help="take the query from this dataset (any format 'epg build' reads)")
    p.add_argument("--frame", type=count(0), metavar="N", help="frame index N of --sequence (0-based)")


def dataset_frame(sequence_path: Path, index: int, options: Any = None) -> Frame:
    """Frame `index` of the dataset at `sequence_path` (a clear error when out of range);
    `options`: the reader's `ReaderOptions` (ROS bag topics and frames). Its pixels are read
    before the reader is closed (no bag stays open)."""
    with open_sequence(sequence_path, reader_options=options) as sequence:
        if not 0 <= index < sequence.num_frames:
            raise EpgError(f"--frame {index} is out of range: the dataset has frames 0 to "
                           f"{sequence.num_frames - 1}", sequence_path)
        frame = sequence.frame(index)
        image, depth = frame.image(), frame.depth()
    return replace(frame, image_loader=lambda: image,
                   depth_loader=None if depth is None else (lambda: depth))


def query_image(args: argparse.Namespace) -> tuple[NDArray[np.uint8], str] | None:
    """The image an image query uses (RGB array) and how to name it: `--image PATH` or
    `--sequence DATASET --frame N`; None when neither is given."""
    frame_given = getattr(args, "frame", None) is not None
    if args.image is not None and (args.sequence is not None or frame_given):
        raise EpgError("give either --image PATH or --sequence DATASET --frame N, not both")
    if args.image is not None:
        return read_rgb(args.image), str(args.image)
    if args.sequence is None and not frame_given:
        return None
    if args.sequence is None or not frame_given:
        raise EpgError("--sequence DATASET and --frame N go together")
    frame = dataset_frame(args.sequence, args.frame)
    return frame.image(), f"{args.sequence} frame {args.frame} ({frame.frame_id})"


def open_multi_search(args: argparse.Namespace, maps: list[Path]) -> MultiMapSearch:
    check_search_outputs(args, getattr(args, "plot", None))
    return MultiMapSearch.open(maps, device=args.device, index_kind=args.index, nprobe=args.nprobe)


def save_grid(search: MapSearch, hits: list[QueryHit], path: Path, data_root: Path | None,
              captions: list[str] | None = None) -> None:
    """Contact sheet of the hits' images, captioned with rank, node and score."""
    with NodeViews(search.graph, data_root if data_root is not None else search.data_root) as views:
        images = [views.image_or_none(h.node) for h in hits]
    labels = captions or [f"#{i + 1} node {h.node} score {h.score:.3f}" for i, h in enumerate(hits)]
    write_image(contact_sheet(images, labels), path)
    missing = sum(im is None for im in images)
    note = f" ({missing} images not found; pass --data-root)" if missing else ""
    print(f"wrote {printable(path)}{note}", file=sys.stderr)


def hit_line(rank: int, hit: QueryHit) -> str:
    x, y, z = hit.position
    relevance = "" if hit.relevance is None else f" relevance {hit.relevance:.2f}"
    return (f"{rank:>3}. node {hit.node:<6} score {hit.score:.4f}{relevance}  at ({x:.2f}, {y:.2f}, "
            f"{z:.2f}) yaw {hit.yaw_deg:6.1f} pitch {hit.pitch_deg:5.1f}  "
            f"{printable(hit.image or hit.frame)}")


def map_hit_line(rank: int, hit: MapHit) -> str:
    return f"{hit_line(rank, hit.hit)}  [{printable(hit.map)}]"
