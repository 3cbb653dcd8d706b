"""`epg weights`: what each encoder needs, where it looks and what is present;
`epg weights download clip|dinov2-vlad`: fetch the paper encoders' weights into the standard
caches (Hugging Face hub cache, read by open_clip and timm) with a progress bar;
`epg weights export [conse|effnet-vlad]`: turn the offline encoders' networks into ONNX files in
the epg cache once (needs torch), so that queries run on ONNX Runtime without importing torch."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import add_json, add_quiet, print_json
from epg.encoders.choice import DOWNLOADABLE
from epg.encoders.weights import EXPORTABLE, download_weights, export_onnx, weights_status


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("weights", help="encoder weights: what is needed and present; download",
                       description=__doc__)
    add_json(p, "the table")
    inner = p.add_subparsers(dest="weights_command", metavar="download|export")
    d = inner.add_parser("download", help="fetch an encoder's weights into the standard cache",
                         description="Fetch the default weights of a paper encoder into the Hugging "
                                     "Face hub cache, where epg (and open_clip, timm) find them.")
    d.add_argument("encoder", choices=DOWNLOADABLE)
    add_quiet(d)
    e = inner.add_parser("export", help="export the offline encoders to ONNX (once; needs torch)",
                         description="Export the networks of the offline encoders (default settings) "
                                     "to ONNX files in the epg cache ($EPG_CACHE_DIR, else "
                                     "$XDG_CACHE_HOME/epg or ~/.cache/epg) and compute conse's "
                                     "class-sentence table, for ONNX Runtime (pip install 'epg[onnx]').")
    e.add_argument("encoders", nargs="*", metavar="ENCODER",
                   help=f"which ({', '.join(EXPORTABLE)}; default both)")
    return p


def run(args: argparse.Namespace) -> int:
    if args.weights_command == "export":
        for exported in export_onnx(args.encoders or EXPORTABLE):
            print(exported)
        return 0
    if args.weights_command == "download":
        path = download_weights(args.encoder, progress=not args.quiet)
        print(f"{args.encoder} weights: {path}", file=sys.stderr)
        return 0
    rows = weights_status()
    if args.json:
        print_json([r.to_json() for r in rows])
        return 0
    for r in rows:
        print(f"{r.encoder}: {'present' if r.present else 'MISSING'}")
        print(f"  needs:    {r.needs}")
        if r.looks_in:
            print(f"  looks in: {'; '.join(r.looks_in)}")
        print(f"  found:    {r.found}")
        if r.download and not r.present:
            print(f"  get them: {r.download}")
        for e in r.exports or []:
            print(f"  onnx {e['network']}: {export_line(e)}")
    return 0


def export_line(state: dict[str, Any]) -> str:
    """One export as `epg weights` shows it: there or not, size, which weights, where."""
    weights = f"{state['weights']}, sha256 {str(state['weights_sha256'])[:16]}"
    if state["exported"]:
        return (f"exported, {state['bytes'] / 1e6:.1f} MB, sha256 {state['sha256'][:16]}, "
                f"matches the torch weights ({weights}); {state['path']}")
    stale = state["other_exports"]
    found = (f"; {len(stale)} export(s) of {' or '.join(sorted({o['reason'] for o in stale}))} "
             f"in the cache, not used: {', '.join(o['path'] for o in stale)}") if stale else ""
    return (f"not exported for the torch weights ({weights}): run `epg weights export`; will be "
            f"{state['path']}{found}")
