"""`epg encoders`: list the installed encoders, their embedding size and where weights come from.

No weights are loaded and nothing is downloaded: availability is a look-up of local files
(packages, the Hugging Face cache, paths in $EPG_CLIP_WEIGHTS / $EPG_DINOV2_WEIGHTS).
"""

from __future__ import annotations

import argparse
from typing import Any

from epg.cli.args import print_json
from epg.encoders.base import registered_encoders
from epg.errors import EpgError

NOTES = {
    "clip": "paper semantic encoder (OpenCLIP ViT-L/14, DataComp-1B); text queries",
    "dinov2-vlad": "paper localization encoder (DINOv2 ViT-g/14-reg values, AnyLoc VLAD + PCA)",
    "conse": "offline semantic encoder; its image side only knows ImageNet's 1000 classes",
    "effnet-vlad": "offline localization encoder (ImageNet EfficientNet-Lite0 features, VLAD)",
    "rootsift-vlad": "weight-free localization baseline (dense RootSIFT, VLAD)",
    "color-histogram": "weight-free toy localization encoder (HSV histogram)",
}


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("encoders", help="list installed encoders and their weights",
                       description=__doc__)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


def encoder_rows() -> list[dict[str, Any]]:
    """One description per registered encoder (default settings), never loading weights."""
    rows = []
    for name, cls in sorted(registered_encoders().items()):
        row: dict[str, Any] = {"name": name, "modality": getattr(cls, "modality", None),
                               "dim": None, "text": False, "map_fitted": False,
                               "weights_available": False, "weights": None,
                               "note": NOTES.get(name, "")}
        missing = getattr(cls, "missing", None)
        if missing is not None:
            row["weights"] = f"not usable: {missing}"
            rows.append(row)
            continue
        try:
            encoder = cls()
            row.update(dim=encoder.dim, text=encoder.supports_text,
                       map_fitted=encoder.needs_prior_fit or not encoder.is_fitted,
                       weights_available=bool(cls.weights_available()),
                       weights=encoder.weights_source(), config=encoder.config())
        except EpgError as exc:
            row["weights"] = f"not usable: {exc}"
        rows.append(row)
    return rows


def run(args: argparse.Namespace) -> int:
    rows = encoder_rows()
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
