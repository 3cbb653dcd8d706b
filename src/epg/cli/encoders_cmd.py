"""`epg encoders`: list the installed encoders, their embedding size and where weights come from.

No weights are loaded and nothing is downloaded: availability is a look-up of local files
(packages, the Hugging Face cache, paths in $EPG_CLIP_WEIGHTS / $EPG_DINOV2_WEIGHTS).
"""

from __future__ import annotations

import argparse
from typing import Any

from epg.cli.args import add_json, print_json
from epg.encoders.base import describe_encoders


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("encoders", help="list installed encoders and their weights",
                       description=__doc__)
    add_json(p, "the table")
    return p


def run(args: argparse.Namespace) -> int:
    rows = describe_encoders()
    if args.json:
        print_json(rows)
        return 0
    print(f"{'encoder':16s} {'modality':12s} {'dim':>5s} {'text':4s} {'weights':8s} source")
    for r in rows:
        dim = "" if r["dim"] is None else str(r["dim"])
        ok = "yes" if r["weights_available"] else "MISSING"
        print(f"{r['name']:16s} {r['modality'] or '?':12s} {dim:>5s} "
              f"{'yes' if r['text'] else 'no':4s} {ok:8s} {r['weights']}")
        if r["note"]:
            print(f"{'':16s}   {r['note']}" + (" [fitted per map: vocabulary + PCA]"
                                               if r["map_fitted"] else ""))
    return 0
