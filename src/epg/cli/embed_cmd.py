"""`epg embed`: embed images and texts with one encoder; print dimensions, norms and scores.

With images and texts, `text_scores` is the cosine of each text against the first image, in
the order given. Encoders fitted per map (the VLAD ones) are fitted on the given images: the
vocabulary (unless `--vocab FILE` gives one) and the PCA (which needs at least 2 images;
`--option pca_dim=0` embeds raw VLADs). The output says so: such embeddings are only
comparable with each other, not with a map's.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from epg.cli.args import add_device, add_json, count, existing_path, print_json
from epg.data.frame import read_rgb
from epg.encoders.base import create_encoder
from epg.errors import EncoderError


def option(text: str) -> tuple[str, Any]:
    """argparse type: KEY=VALUE with VALUE parsed as JSON when it is (`pca_dim=0`,
    `image_size=[448,336]`), else kept as a string (`weights=/path/ckpt.pt`)."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got '{text}'")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("embed", help="embed images and texts with one encoder",
                       description=__doc__)
    p.add_argument("--encoder", required=True, help="registry name (see `epg encoders`)")
    p.add_argument("--image", action="append", default=[], type=existing_path,
                   metavar="PATH", help="an image file (repeatable)")
    p.add_argument("--text", action="append", default=[], metavar="TEXT",
                   help="a text query (repeatable; semantic encoders)")
    p.add_argument("--option", action="append", default=[], type=option, metavar="KEY=VALUE",
                   help="an encoder setting, e.g. pca_dim=0 or weights=PATH (repeatable)")
    p.add_argument("--vocab", type=existing_path, metavar="FILE",
                   help="VLAD vocabulary (.safetensors from `epg fit-vocab`) to use")
    add_device(p)
    p.add_argument("--batch-size", type=count(1, 4096), help="images per forward pass")
    add_json(p, "the embeddings")
    return p


def run(args: argparse.Namespace) -> int:
    if not args.image and not args.text:
        raise EncoderError("give at least one --image or --text")
    options = dict(args.option)
    if args.device is not None:
        options["device"] = args.device
    if args.batch_size is not None:
        options["batch_size"] = args.batch_size
    encoder = create_encoder(args.encoder, **options)
    images = [read_rgb(p) for p in args.image]
    fitted_on = None
    if args.vocab is not None:
        if not hasattr(encoder, "load_vocabulary"):
            raise EncoderError(f"encoder '{encoder.name}' does not use a VLAD vocabulary")
        encoder.load_vocabulary(args.vocab)
    if images and not encoder.is_fitted:
        if encoder.needs_prior_fit:
            encoder.fit_prior(images)
        image_emb = encoder.fit_map(encoder.map_features(images))
        fitted_on = f"the {len(images)} given image(s)"
    elif images:
        image_emb = encoder.encode(images)
    else:
        image_emb = np.zeros((0, encoder.dim), dtype=np.float32)
    text_emb = encoder.encode_text(args.text) if args.text else None

    out: dict[str, Any] = {"encoder": encoder.describe(), "weights": encoder.weights_source(),
                           "device": str(getattr(encoder, "device", "cpu")),
                           "fitted_on": fitted_on,
                           "images": [{"path": str(p), "dim": int(e.shape[0]),
                                       "norm": float(np.linalg.norm(e))}
                                      for p, e in zip(args.image, image_emb)]}
    if text_emb is not None:
        out["texts"] = [{"text": t, "dim": int(e.shape[0]), "norm": float(np.linalg.norm(e))}
                        for t, e in zip(args.text, text_emb)]
        if len(image_emb):
            out["text_scores"] = [float(s) for s in text_emb @ image_emb[0]]
    if args.json:
        print_json(out)
        return 0
    d = out["encoder"]
    print(f"encoder {d['name']} ({d['modality']}, {d['dim']}-d) on {out['device']}; "
          f"weights: {out['weights']}")
    if fitted_on:
        print(f"fitted (vocabulary/PCA) on {fitted_on}: comparable only with each other")
    for row in out["images"]:
        print(f"image {row['path']}: dim {row['dim']}, norm {row['norm']:.4f}")
    for n, row in enumerate(out.get("texts", [])):
        score = f", cosine to first image {out['text_scores'][n]:+.4f}" \
            if "text_scores" in out else ""
        print(f"text {row['text']!r}: dim {row['dim']}, norm {row['norm']:.4f}{score}")
    return 0
