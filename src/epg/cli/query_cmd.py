"""`epg query MAP... "TEXT"`, `epg query MAP... --image PATH` or `epg query MAP --sequence
DATASET --frame N`: the nodes that best match. A text query also says whether the map holds
what it names at all (relevance against the encoder's threshold; `--json` has `found`).

With several maps (one per building or drive) the answers are merged by score and each hit
names its map."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from epg.cli.args import existing_path, print_json
from epg.cli.search_args import (
    add_frame_options,
    add_search_options,
    check_text_argument,
    hit_line,
    map_hit_line,
    open_multi_search,
    open_search,
    query_image,
    save_grid,
)
from epg.data.frame import read_rgb
from epg.errors import EpgError
from epg.io.text import printable
from epg.tasks.answers import image_query_answer, image_verdict, text_query_answer
from epg.tasks.extract import unreadable_message


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("query", help="ask a map in words or with a picture", description=__doc__)
    add_search_options(p, several=True)
    p.add_argument("text", nargs="?", help="what to look for (semantic embeddings); the last "
                   "positional argument unless --image is given")
    p.add_argument("--image", type=existing_path, metavar="PATH",
                   help="an image to look for instead (localization embeddings)")
    add_frame_options(p)
    p.add_argument("--modality", choices=["localization", "semantic"], default="localization",
                   help="embeddings an image query uses (localization)")
    return p


def run(args: argparse.Namespace) -> int:
    maps = list(args.maps) + ([] if args.text is None else [args.text])
    image_given = args.image is not None or args.sequence is not None
    text = None if image_given else (str(maps.pop()) if len(maps) > 1 else None)
    args.text, args.map, args.maps = text, maps[0], maps
    if text is not None:
        check_text_argument(text)
    if len(maps) > 1:
        if (text is None) == (args.image is None):
            raise EpgError("give either a TEXT query or --image PATH")
        return run_several(args, [Path(m) for m in maps])
    image = query_image(args)
    if (args.text is None) == (image is None):
        raise EpgError("give either a TEXT query, or --image PATH, or --sequence DATASET --frame N")
    search = open_search(args)
    if image is not None:
        pixels, name = image
        hits = search.image(pixels, args.k, args.modality)
        if args.save_grid:
            save_grid(search, hits, args.save_grid, args.data_root)
        if args.json:
            print_json(image_query_answer(search.graph, name, args.modality, hits))
            return 0
        print(printable(f"image {name}: {len(hits)} results"))
        for rank, hit in enumerate(hits, 1):
            print(hit_line(rank, hit))
        if args.modality == "localization" and hits:
            print(image_verdict(search.graph, hits[0].score).line())
        return 0
    answer = search.answer(args.text, args.k)
    if args.save_grid:
        save_grid(search, answer.hits, args.save_grid, args.data_root)
    if args.json:
        print_json(text_query_answer(answer))
        return 0
    if answer.reason is not None:
        print(printable(answer.not_found_message()))
        return 0
    if answer.found:
        print(f'"{printable(args.text)}": {len(answer.hits)} results')
    else:
        print(printable(answer.not_found_message()) + "; the closest results:")
    for rank, hit in enumerate(answer.hits, 1):
        print(hit_line(rank, hit))
    return 0


def run_several(args: argparse.Namespace, maps: list[Path]) -> int:
    """One ranking over several maps, each hit naming its map."""
    if args.save_grid:
        raise EpgError("--save-grid takes one map")
    search = open_multi_search(args, maps)
    reason = None if args.image is not None else search.unreadable(args.text)
    if reason is not None:
        if args.json:
            print_json({"query": args.text, "kind": "text", "modality": "semantic",
                        "maps": list(search.searches), "results": [], "found": False, "reason": reason})
        else:
            print(printable(unreadable_message(args.text, reason)))
        return 0
    if args.image is not None:
        hits = search.image(read_rgb(args.image), args.k, args.modality)
        query, modality = str(args.image), args.modality
    else:
        hits = search.text(args.text, args.k)
        query, modality = args.text, "semantic"
    if args.json:
        print_json({"query": query, "kind": "image" if args.image is not None else "text",
                    "modality": modality, "maps": list(search.searches),
                    "results": [h.to_json() for h in hits]})
    else:
        what = f"image {args.image}" if args.image is not None else f'"{args.text}"'
        print(f"{what}: {len(hits)} results from {len(maps)} maps")
        for rank, hit in enumerate(hits, 1):
            print(map_hit_line(rank, hit))
    return 0
