"""`epg index MAP --kind ivf`: build the search indexes once and store them in the map."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from epg.graph.storage import load_map, save_map
from epg.tasks.index import EmbeddingIndex
from epg.tasks.query import STORED_INDEX_PREFIX


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("index", help="store search indexes in a map", description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    p.add_argument("--kind", choices=["auto", "exact", "ivf", "none"], default="auto",
                   help="index to store; 'none' removes stored indexes (auto: ivf above 50 k nodes)")
    return p


def run(args: argparse.Namespace) -> int:
    graph = load_map(args.map, mmap=False)
    extras = {k: v for k, v in graph.extras.items() if not k.startswith(STORED_INDEX_PREFIX)}
    if args.kind != "none":
        for modality, embedding in graph.embeddings.items():
            t0 = time.perf_counter()
            index = EmbeddingIndex(embedding, args.kind)
            extras[STORED_INDEX_PREFIX + modality] = index.to_bytes()
            print(f"{modality}: {index.kind} index over {index.size} nodes, "
                  f"{extras[STORED_INDEX_PREFIX + modality].nbytes / 1e6:.2f} MB, "
                  f"built in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    graph.extras = extras
    save_map(graph, args.map)
    print(f"wrote {args.map}", file=sys.stderr)
    return 0
