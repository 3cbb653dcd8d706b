"""Encoder quality and speed: 7-Scenes retrieval recall, photo/caption accuracy, images/s.

Recall protocol (7-Scenes RedKitchen, 1000 frames): database = every frame of 0-499,
queries = every 10th frame of 500-999 that has a database frame within 0.8 m. A query is
correct at K when one of its top-K database frames is within the distance (and, for the
"+30deg" columns, a relative rotation angle of at most 30 degrees). Vocabulary and PCA are
fitted on the database frames; "raw" is the VLAD without PCA (AnyLoc). Chance = expected
recall of random database frames; "bound" = queries that have any correct database frame.

Captions: each photo (scikit-image / matplotlib / scikit-learn sample photos, all shipped
inside those packages) is matched against all captions; accuracy = right caption ranked first.

Speed: images/s and peak memory per encoder at its default input size, each encoder in its
own process (peak RSS; torch.cuda.max_memory_allocated on a GPU). The paper models (clip,
dinov2-vlad) run with their real weights when present, else with RANDOM weights (said in the
table); on a CPU they are only measured with --paper (ViT-g takes tens of seconds an image).

    python benchmarks/bench_encoders.py                 # everything, ~5 min on 2 CPU cores
    python benchmarks/bench_encoders.py --only recall --localization effnet-vlad
    python benchmarks/bench_encoders.py --sweep         # effnet-vlad block / input size sweep
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.frame import read_rgb
from epg.encoders.base import Encoder, create_encoder, encoder_class, l2_normalize
from epg.errors import EpgError

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = (("0.3m", 0.3, None), ("0.8m", 0.8, None),
              ("0.3m+30deg", 0.3, 30.0), ("0.8m+30deg", 0.8, 30.0))
LOCALIZATION = ("effnet-vlad", "rootsift-vlad", "dinov2-vlad")
SEMANTIC = ("conse", "clip")
PAPER = ("clip", "dinov2-vlad")


# --- data --------------------------------------------------------------------------------
def default_data() -> Path:
    return Path(os.environ.get("EPG_DATA", ROOT.parent / "shared" / "data")) / "7scenes-redkitchen"


class Split:
    """Database / query frames with poses and decoded images."""

    def __init__(self, path: Path, db: Sequence[int], queries: Sequence[int],
                 coarse: float = 0.8) -> None:
        from epg.data.detect import open_sequence

        seq = open_sequence(path)
        self.db = list(db)
        poses = {i: seq.frame(i).pose for i in self.db}
        db_xyz = np.stack([poses[i][:3, 3] for i in self.db])
        cand = {i: seq.frame(i).pose for i in queries}
        self.queries = [q for q in queries
                        if np.linalg.norm(db_xyz - cand[q][:3, 3], axis=1).min() <= coarse]
        poses.update(cand)
        self.db_xyz = db_xyz
        self.db_rot = np.stack([poses[i][:3, :3] for i in self.db])
        self.q_xyz = np.stack([poses[q][:3, 3] for q in self.queries])
        self.q_rot = np.stack([poses[q][:3, :3] for q in self.queries])
        self.db_images = [seq.frame(i).image() for i in self.db]
        self.q_images = [seq.frame(q).image() for q in self.queries]

    def correct(self, dist: float, angle: float | None) -> NDArray[np.bool_]:
        """[queries, db] whether a database frame is a correct answer for a query."""
        d = np.linalg.norm(self.q_xyz[:, None] - self.db_xyz[None], axis=2)
        ok = d <= dist
        if angle is not None:
            cos = (np.einsum("qij,dij->qd", self.q_rot, self.db_rot) - 1.0) / 2.0
            ok &= np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) <= angle
        return ok


def recalls(split: Split, db: NDArray[np.float32], q: NDArray[np.float32],
            ks: Sequence[int] = (1, 5)) -> dict[str, float]:
    order = np.argsort(-(q @ db.T), axis=1)
    out = {}
    for name, dist, angle in THRESHOLDS:
        ok = split.correct(dist, angle)
        for k in ks:
            hit = np.take_along_axis(ok, order[:, :k], axis=1).any(axis=1)
            out[f"{name}@{k}"] = 100.0 * float(hit.mean())
    return out


def chance_and_bound(split: Split, ks: Sequence[int] = (1, 5)) -> tuple[dict[str, float],
                                                                        dict[str, float]]:
    """Expected recall of K random database frames, and the fraction of answerable queries."""
    from math import comb

    n = len(split.db)
    chance, bound = {}, {}
    for name, dist, angle in THRESHOLDS:
        m = split.correct(dist, angle).sum(axis=1)
        for k in ks:
            chance[f"{name}@{k}"] = 100.0 * float(np.mean([1 - comb(n - c, k) / comb(n, k)
                                                           for c in m]))
            bound[f"{name}@{k}"] = 100.0 * float((m > 0).mean())
    return chance, bound


def print_recall_table(rows: list[tuple[str, dict[str, float]]]) -> None:
    cols = [f"{name}@{k}" for name, _, _ in THRESHOLDS for k in (1, 5)]
    print(f"{'method':34s} " + " ".join(f"{c:>13s}" for c in cols))
    for label, r in rows:
        print(f"{label:34s} " + " ".join(f"{r[c]:13.1f}" for c in cols))


def usable_encoders(names: Sequence[str], device: str | None) -> Iterator[tuple[str, Encoder]]:
    """The named encoders that can run here; the others are reported as skipped, with why."""
    for name in names:
        try:
            enc = create_encoder(name, **({"device": device} if device else {}))
        except EpgError as exc:
            print(f"{name}: skipped, {exc}")
            continue
        if not type(enc).weights_available():
            print(f"{name}: skipped, {enc.weights_source()}")
            continue
        yield name, enc


def bench_recall(split: Split, names: Sequence[str], device: str | None) -> None:
    chance, bound = chance_and_bound(split)
    print(f"\n## Recall, 7-Scenes RedKitchen: {len(split.db)} database frames, "
          f"{len(split.queries)} queries (R@K %)")
    rows: list[tuple[str, dict[str, float]]] = [("chance (random database frame)", chance),
                                                ("bound (query has a correct frame)", bound)]
    for name, enc in usable_encoders(names, device):
        try:
            t0 = time.perf_counter()
            enc.fit_prior(split.db_images)
            db_raw = enc.map_features(split.db_images)
            db = enc.fit_map(db_raw)
            q_raw = enc.map_features(split.q_images)
            q = enc.project(q_raw)
            seconds = time.perf_counter() - t0
        except EpgError as exc:
            print(f"{name}: skipped, {exc}")
            continue
        rows.append((f"{name} PCA {enc.dim}", recalls(split, db, q)))
        rows.append((f"{name} raw VLAD {db_raw.shape[1]}",
                     recalls(split, l2_normalize(db_raw), l2_normalize(q_raw))))
        print(f"{name}: fitted and encoded {len(split.db) + len(split.queries)} images "
              f"in {seconds:.0f} s")
    print_recall_table(rows)


# --- captions ----------------------------------------------------------------------------
def caption_set() -> list[tuple[str, NDArray[np.uint8], str]]:
    """(source, RGB photo, caption) from sample photos shipped inside installed packages."""
    import skimage.data as sk

    def rgb(a: NDArray[Any]) -> NDArray[np.uint8]:
        a = np.asarray(a)
        if a.dtype == bool:
            a = (~a).astype(np.uint8) * 255
        if a.ndim == 2:
            a = np.stack([a] * 3, axis=2)
        return np.ascontiguousarray(a[..., :3]).astype(np.uint8)

    items: list[tuple[str, Callable[[], NDArray[Any]], str]] = [
        ("skimage chelsea", sk.chelsea, "a cat"),
        ("skimage astronaut", sk.astronaut, "an astronaut"),
        ("skimage coffee", sk.coffee, "a cup of coffee"),
        ("skimage rocket", sk.rocket, "a rocket on a launch pad"),
        ("skimage camera", sk.camera, "a man with a camera on a tripod"),
        ("skimage motorcycle_left", lambda: sk.stereo_motorcycle()[0], "a motorcycle"),
        ("skimage coins", sk.coins, "coins"),
        ("skimage clock", sk.clock, "a clock"),
        ("skimage horse", sk.horse, "a horse"),
        ("skimage moon", sk.moon, "the moon"),
        ("skimage brick", sk.brick, "a brick wall"),
    ]
    out = []
    for source, load, caption in items:
        try:
            out.append((source, rgb(load()), caption))
        except (OSError, ValueError, ImportError):
            continue
    try:
        import matplotlib.cbook

        with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as f:
            import cv2

            bgr = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)
            out.append(("matplotlib grace_hopper", bgr[..., ::-1].copy(),
                        "a woman in a military uniform"))
    except (ImportError, OSError, ValueError):
        pass
    try:
        from sklearn.datasets import load_sample_image

        out.append(("sklearn china", load_sample_image("china.jpg"), "a temple"))
        out.append(("sklearn flower", load_sample_image("flower.jpg"), "a flower"))
    except (ImportError, OSError, ValueError):
        pass
    return out


def bench_captions(names: Sequence[str], device: str | None) -> None:
    photos = caption_set()
    captions = [c for _, _, c in photos]
    print(f"\n## Photo -> caption, {len(photos)} photos from package sample data "
          "(right caption ranked first among all)")
    for name, enc in usable_encoders(names, device):
        try:
            scores = enc.encode([p for _, p, _ in photos]) @ enc.encode_text(captions).T
        except EpgError as exc:
            print(f"{name}: skipped, {exc}")
            continue
        best = np.argmax(scores, axis=1)
        ranks = [int((scores[i] > scores[i, i]).sum()) + 1 for i in range(len(photos))]
        acc = 100.0 * float(np.mean(best == np.arange(len(photos))))
        back = 100.0 * float(np.mean(np.argmax(scores, axis=0) == np.arange(len(photos))))
        print(f"{name}: image->caption top-1 {acc:.0f}% "
              f"({int((best == np.arange(len(photos))).sum())}/{len(photos)}), "
              f"caption->image top-1 {back:.0f}%, mean rank {np.mean(ranks):.2f}")
        for i, (source, _, caption) in enumerate(photos):
            mark = "ok " if best[i] == i else "MISS"
            print(f"  {mark} {source:24s} {caption!r:36s} rank {ranks[i]:2d}  "
                  f"top: {captions[best[i]]!r}")


# --- speed -------------------------------------------------------------------------------
def speed_worker(name: str, n: int, device: str | None, paper_random: bool) -> dict[str, Any]:
    """Images/s of `encode` on n 640x480 frames (fitting excluded), peak memory."""
    import torch

    runtime: dict[str, Any] = {"device": device} if device else {}
    cls = encoder_class(name)
    weights = "real"
    if name in PAPER and not cls.weights_available():
        if not paper_random:
            return {"name": name, "skipped": "no weights (use --paper for random weights)"}
        weights = "RANDOM"
        if name == "dinov2-vlad":
            runtime["weights"] = "random"
    random_clip = name == "clip" and weights == "RANDOM"
    enc = _random_clip(runtime) if random_clip else create_encoder(name, **runtime)
    rng = np.random.default_rng(0)
    path = default_data()
    if path.is_dir():
        images = [read_rgb(path / f"frame-{i:06d}.color.jpg") for i in range(0, 10 * n, 10)]
    else:
        images = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(n)]
    dim = enc.dim
    if not enc.is_fitted:
        fit = images[: max(3, min(8, n))]
        enc.fit_prior(fit)
        enc.fit_map(enc.map_features(fit))
    dev = getattr(enc, "device", torch.device("cpu"))
    enc.encode(images[:1])
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    enc.encode(images)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t0
    text_s = None
    if enc.supports_text:
        t1 = time.perf_counter()
        enc.encode_text([f"a photo of object {i}" for i in range(64)])
        text_s = (time.perf_counter() - t1) / 64
    rss = peak_rss_bytes()
    gpu = torch.cuda.max_memory_allocated(dev) if dev.type == "cuda" else None
    size = getattr(enc, "crop_size", None) or getattr(enc, "image_size", None)
    return {"name": name, "device": str(dev), "weights": weights, "images": n,
            "images_per_s": n / seconds, "input": size, "dim": dim,
            "peak_rss_mib": rss / 2**20, "peak_gpu_mib": None if gpu is None else gpu / 2**20,
            "text_ms": None if text_s is None else 1000 * text_s}


def peak_rss_bytes() -> int:
    """This process's peak resident memory (VmHWM; ru_maxrss would carry the parent's peak
    across fork + exec on Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * (1 if sys.platform == "darwin"
                                                                 else 1024)


def _random_clip(runtime: dict[str, Any]) -> Encoder:
    """The paper CLIP architecture with random weights, through a saved checkpoint."""
    import tempfile

    import open_clip
    import torch

    from epg.encoders.clip import DEFAULT_MODEL

    model = open_clip.create_model(DEFAULT_MODEL)
    path = Path(tempfile.mkdtemp()) / "random-clip.pt"
    torch.save(model.state_dict(), path)
    del model
    return create_encoder("clip", weights=str(path), **runtime)


def bench_speed(names: Sequence[str], n: int, device: str | None, paper: bool) -> None:
    import torch

    on_gpu = torch.cuda.is_available() and (device is None or device.startswith("cuda"))
    print(f"\n## Speed, {n} 7-Scenes frames (640x480 decoded) per encoder, each in its own "
          f"process; torch {torch.__version__}, {os.cpu_count()} CPUs, "
          f"GPU: {torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none'}")
    print(f"{'encoder':15s} {'device':7s} {'weights':8s} {'input':>9s} {'dim':>5s} "
          f"{'img/s':>7s} {'text ms':>8s} {'peak RSS MiB':>13s} {'peak GPU MiB':>13s}")
    for name in names:
        run_paper = paper or on_gpu
        count = n if name not in PAPER or on_gpu else min(n, 2)
        cmd = [sys.executable, __file__, "--speed-worker", name, "--speed-images", str(count)]
        if device:
            cmd += ["--device", device]
        if run_paper:
            cmd.append("--paper")
        proc = subprocess.run(cmd, capture_output=True, text=True)
        try:
            r = json.loads(proc.stdout.strip().splitlines()[-1])
        except (IndexError, json.JSONDecodeError):
            tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            print(f"{name:15s} failed: {tail}")
            continue
        if "skipped" in r:
            print(f"{name:15s} skipped: {r['skipped']}")
            continue
        size = "x".join(map(str, r["input"])) if isinstance(r["input"], list) else str(r["input"])
        text = "" if r["text_ms"] is None else f"{r['text_ms']:.1f}"
        gpu = "" if r["peak_gpu_mib"] is None else f"{r['peak_gpu_mib']:.0f}"
        print(f"{name:15s} {r['device']:7s} {r['weights']:8s} {size:>9s} {r['dim']:5d} "
              f"{r['images_per_s']:7.2f} {text:>8s} {r['peak_rss_mib']:13.0f} {gpu:>13s}")


# --- effnet-vlad block / input size sweep -------------------------------------------------
def bench_sweep(split: Split, sizes: Sequence[tuple[int, int]], blocks: Sequence[int]) -> None:
    """Recall of effnet-vlad for each (input size, block), one forward pass per size."""
    import torch

    from epg.encoders import effnet
    from epg.encoders.device import to_tensor
    from epg.encoders.vlad import fit_pca, fit_vocabulary, vlad

    model = effnet.load_backbone("cpu")
    images = split.db_images + split.q_images
    ndb = len(split.db_images)
    print(f"\n## effnet-vlad sweep: {ndb} database frames, {len(split.queries)} queries; "
          "score = mean R@1 over the four thresholds")
    rows = []
    for w, h in sizes:
        feats: dict[int, list[NDArray[np.float32]]] = {b: [] for b in blocks}
        t0 = time.perf_counter()
        for s in range(0, len(images), 16):
            x = to_tensor(images[s:s + 16], w, h, effnet.MEAN, effnet.STD, torch.device("cpu"))
            with torch.inference_mode():
                y = model._swish(model._bn0(model._conv_stem(x)))
                outs = {}
                for b, blk in enumerate(model._blocks):
                    y = blk(y)
                    outs[b] = y
                outs[effnet.HEAD] = model._swish(model._bn1(model._conv_head(y)))
            for b in blocks:
                f = torch.nn.functional.normalize(outs[b].flatten(2).transpose(1, 2), dim=2)
                feats[b].extend(f.numpy())
        forward_s = (time.perf_counter() - t0) / len(images)
        for b in blocks:
            centroids = fit_vocabulary(feats[b][:ndb], 32, 0)
            v = np.stack([vlad(f, centroids) for f in feats[b]])
            variants = {"raw": (v[:ndb], v[ndb:])}
            for label, whiten in (("pca512 whitened", True), ("pca512", False)):
                pca = fit_pca(v[:ndb], 512, whiten)
                variants[label] = (l2_normalize(pca(v[:ndb])), l2_normalize(pca(v[ndb:])))
            for label, (db, q) in variants.items():
                r = recalls(split, db, q)
                score = float(np.mean([r[f"{n}@1"] for n, _, _ in THRESHOLDS]))
                rows.append((f"{w}x{h} block {b:2d} ({effnet.CHANNELS[b]}-d) {label}", r, score,
                             1.0 / forward_s))
                print(f"{rows[-1][0]:42s} score {score:5.1f}  "
                      + " ".join(f"{k}={x:.0f}" for k, x in r.items())
                      + f"  {1.0 / forward_s:.1f} img/s forward", flush=True)


# --- main --------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=default_data(), help="7-Scenes RedKitchen folder")
    p.add_argument("--only", choices=("recall", "captions", "speed"), action="append",
                   help="run only these parts (repeatable)")
    p.add_argument("--localization", nargs="*", default=None,
                   help=f"localization encoders (default: {' '.join(LOCALIZATION)})")
    p.add_argument("--semantic", nargs="*", default=list(SEMANTIC))
    p.add_argument("--device", default=None)
    p.add_argument("--db-step", type=int, default=1, help="database = every Nth frame of 0-499")
    p.add_argument("--query-step", type=int, default=10, help="queries: every Nth of 500-999")
    p.add_argument("--speed-images", type=int, default=16)
    p.add_argument("--paper", action="store_true",
                   help="on a CPU also time clip / dinov2-vlad (random weights if none)")
    p.add_argument("--sweep", action="store_true", help="effnet-vlad block / input size sweep")
    p.add_argument("--sweep-sizes", default="224x168,320x240,448x336,640x480")
    p.add_argument("--sweep-blocks", default="7,10,12,14,15,16")
    p.add_argument("--speed-worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.speed_worker:
        print(json.dumps(speed_worker(args.speed_worker, args.speed_images, args.device,
                                      args.paper)))
        return 0
    db, queries = range(0, 500, args.db_step), range(500, 1000, args.query_step)
    if args.sweep:
        split = Split(args.data, db, queries)
        sizes = [tuple(int(v) for v in s.split("x")) for s in args.sweep_sizes.split(",")]
        bench_sweep(split, sizes, [int(b) for b in args.sweep_blocks.split(",")])
        return 0
    parts = set(args.only or ("recall", "captions", "speed"))
    localization = list(LOCALIZATION) if args.localization is None else args.localization
    if "recall" in parts:
        if not args.data.is_dir():
            print(f"recall: skipped, {args.data} not found (set EPG_DATA or --data)")
        else:
            bench_recall(Split(args.data, db, queries), localization, args.device)
    if "captions" in parts:
        bench_captions(args.semantic, args.device)
    if "speed" in parts:
        bench_speed([*args.semantic, *localization], args.speed_images, args.device, args.paper)
    return 0


if __name__ == "__main__":
    sys.exit(main())
