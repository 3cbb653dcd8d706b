"""int8 image encoder: ONNX Runtime dynamic quantisation of effnet-vlad's descriptor network,
measured against the fp32 export on re-localization recall and speed, in one run.

    python benchmarks/bench_int8.py [--protocol 7scenes-redkitchen] [--max-queries 200]
                                    [--methods simple,bundle] [--root DATA]

Quantises the cached export (`epg weights export effnet-vlad` first) with
`onnxruntime.quantization.quantize_dynamic` (after `quant_pre_process`), unsigned and signed
8-bit weights, into a temporary folder (only the graphs ONNX Runtime loads are cached, keyed
by their source: nothing here changes what a map uses). Then, per variant: the descriptors'
cosine to fp32 on the protocol's query frames; CPU milliseconds per image on one ONNX Runtime
thread (batch 1 and batch 8, min of repeats); `epg eval reloc`'s Recall@1/@5 (coarse, fine)
with the map built and queried by that variant. Decision rule (issue 34): int8 is taken
only if R@1 drops by <= 1 point.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from epg.encoders import effnet
from epg.encoders.runtime import onnx_session
from epg.eval.protocol import Protocol
from epg.eval.reloc import EvalOptions, evaluate


def quantized(export: Path, folder: Path) -> dict[str, Path]:
    """fp32 and the int8 variants of `export` (dynamic quantisation of every Conv/MatMul)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = folder / "pre.onnx"
    quant_pre_process(str(export), str(pre))
    variants = {"fp32": export}
    for name, weight_type in (("int8-u8", QuantType.QUInt8), ("int8-s8", QuantType.QInt8)):
        quantize_dynamic(str(pre), str(folder / f"{name}.onnx"), weight_type=weight_type)
        variants[name] = folder / f"{name}.onnx"
    return variants


@contextmanager
def descriptors_from(path: Path) -> Iterator[None]:
    """effnet-vlad computes its descriptors with the network in `path` inside the block."""
    original = effnet.descriptors_onnx
    effnet.descriptors_onnx = lambda block, width, height: path  # type: ignore[assignment]
    try:
        yield
    finally:
        effnet.descriptors_onnx = original  # type: ignore[assignment]


def cpu_ms_per_image(path: Path, x: np.ndarray, repeats: int) -> float:
    session = onnx_session(str(path))
    session.run(None, {"images": x})
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        session.run(None, {"images": x})
        best = min(best, time.process_time() - t0)
    return 1e3 * best / len(x)


def network_figures(variants: dict[str, Path], protocol: Protocol, root: Path) -> None:
    from epg.encoders.device import to_array
    from epg.eval.protocol import open_scenes

    query = open_scenes(protocol, root)[1][0]
    indices = query.table.indices
    picks = np.linspace(0, len(indices) - 1, 16).astype(int)
    images = [query.sequence.frame(int(indices[i])).image() for i in picks]
    x = to_array(images, *effnet.DEFAULT_IMAGE_SIZE, effnet.MEAN, effnet.STD)
    reference = onnx_session(str(variants["fp32"])).run(None, {"images": x})[0]
    for name, path in variants.items():
        out = onnx_session(str(path)).run(None, {"images": x})[0]
        cosine = np.sum(reference * out, axis=2) / np.maximum(
            np.linalg.norm(reference, axis=2) * np.linalg.norm(out, axis=2), 1e-12)
        print(f"{name:8s} {path.stat().st_size / 1e6:5.1f} MB  descriptor cosine to fp32 median "
              f"{np.median(cosine):.4f} (5th pct {np.percentile(cosine, 5):.4f})  CPU per image, "
              f"1 thread: batch 1 {cpu_ms_per_image(path, x[:1], 15):.1f} ms, batch 8 "
              f"{cpu_ms_per_image(path, x[:8], 4):.1f} ms", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocol", default="7scenes-redkitchen")
    parser.add_argument("--root", type=Path, default=Path(os.environ.get(
        "EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")))
    parser.add_argument("--max-queries", type=int, default=200)
    parser.add_argument("--methods", default="simple,bundle")
    parser.add_argument("--variants", default="fp32,int8-u8", help="which to evaluate for recall")
    args = parser.parse_args()
    from epg.encoders.runtime import set_onnx_threads

    set_onnx_threads(1)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    protocol = Protocol.load(args.protocol)
    export = effnet.descriptors_onnx(effnet.DEFAULT_BLOCK, *effnet.DEFAULT_IMAGE_SIZE)
    with tempfile.TemporaryDirectory(prefix="bench-int8-") as folder:
        variants = quantized(export, Path(folder))
        network_figures(variants, protocol, args.root)
        options = EvalOptions(methods=tuple(args.methods.split(",")), max_queries=args.max_queries,
                              data_root=args.root)
        for name in args.variants.split(","):
            with descriptors_from(variants[name]):
                report = evaluate(protocol, options, progress=False)
            for m in report.methods:
                print(f"{name:8s} {m.method:8s} n {m.queries}  " + "  ".join(
                    f"{k} {m.recall_text(k)}" for k in ("coarse_r1", "coarse_r5", "fine_r1", "fine_r5")),
                    flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
