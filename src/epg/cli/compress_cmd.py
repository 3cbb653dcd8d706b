"""`epg compress MAP -o SMALL.epg --bytes 64`: product-quantise a map's embeddings (OPQ + PQ).

The input is verified whole first (a damaged map is refused, never rewritten with fresh
checksums) and may not be the output; an already compressed map (codes without fp16) is
refused."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import add_output, add_quiet, count, existing_path
from epg.graph.codec import MAX_NBITS, MAX_SUB_QUANTIZERS, CodecSpec, codec_changes
from epg.graph.compress import compress_graph
from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output
from epg.tasks.verdict import calibrate_and_store


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("compress", help="store a map's embeddings as OPQ/PQ codes",
                       description=__doc__)
    p.add_argument("map", type=existing_path, metavar="MAP.epg")
    add_output(p, "SMALL.epg")
    p.add_argument("--bytes", type=count(1, MAX_SUB_QUANTIZERS), default=CodecSpec.m,
                   help=f"bytes per node and modality (sub-quantisers, {CodecSpec.m})")
    p.add_argument("--bits", type=count(1, MAX_NBITS), default=CodecSpec.nbits,
                   help=f"bits per sub-quantiser ({CodecSpec.nbits}; small maps use fewer automatically)")
    p.add_argument("--no-opq", action="store_true", help="plain PQ (no learnt rotation)")
    p.add_argument("--keep-fp16", action="store_true",
                   help="keep the fp16 vectors beside the codes (exact re-ranking of a short list)")
    p.add_argument("--force", action="store_true",
                   help="compress even where the codebook outweighs what the codes save (small maps)")
    p.add_argument("--modality", action="append", choices=["semantic", "localization"],
                   help="compress only this modality (repeat; default all)")
    add_quiet(p)
    return p


def spec_of(opq: bool, m: int, nbits: int) -> CodecSpec:
    return CodecSpec.parse(f"{'opq' if opq else 'pq'}{m}x{nbits}")


def run(args: argparse.Namespace) -> int:
    spec = spec_of(not args.no_opq, args.bytes, args.bits)
    check_output(args.output, [args.map], what="map")
    graph = load_map(args.map, mmap=True, verify=True)
    before = Path(args.map).stat().st_size
    small = compress_graph(graph, spec, keep_fp16=args.keep_fp16, modalities=args.modality, force=args.force,
                           log=(lambda _m: None) if args.quiet else lambda m: print(m, file=sys.stderr))
    if small is not graph:
        calibrate_and_store(small)
    made = [f"{m} {c.name}" + (codec_changes(c, spec, len(small)) if args.quiet else "")
            for m, c in sorted(small.codecs.items()) if c is not graph.codecs.get(m)]
    save_map(small, args.output)
    after = Path(args.output).stat().st_size
    what = (", ".join(made) + (", fp16 kept" if args.keep_fp16 else "")) if made else \
        "nothing compressed: the embeddings stay fp16"
    print(f"wrote {args.output}: {len(small)} nodes, {before / 1e6:.2f} MB -> {after / 1e6:.2f} MB "
          f"({what})", file=sys.stderr)
    return 0
