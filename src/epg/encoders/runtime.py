"""Which runtime executes the offline encoders' networks: ONNX Runtime or torch.

torch is the reference and the only way to make the ONNX files: each network is exported once
per machine from the weights that ship in the PyPI packages (at first use, or by
`epg weights export`) into the epg cache (`epg.encoders.cache`), keyed by the weights'
SHA-256 and the input shape. ONNX Runtime then runs it on the CPU without importing torch:
a cold `epg query` no longer pays 3-6 s of `import torch` plus transformers.

Choice (`backend=` or $EPG_BACKEND): `torch`, `onnx`, or `auto` (default): ONNX Runtime when it
is installed and the encoder runs on the CPU (no device asked for and no GPU visible, or
`cpu`), else torch. Both give the same embeddings to cosine >= 0.9999 (tests check), not
the same bytes: a map records the backend that encoded it, and builds are byte-identical
within one backend.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from importlib.util import find_spec
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from epg.encoders.cache import cache_dir, cached_file, entry_path, file_cached, file_digest
from epg.encoders.device import DEVICE_ENV, TORCH_MISSING, select_device
from epg.errors import EncoderError, EpgError

if TYPE_CHECKING:
    import torch

Backend = Literal["torch", "onnx"]
BACKENDS = ("auto", "torch", "onnx")
BACKEND_ENV = "EPG_BACKEND"
OPSET = 17
EXPORT_FORMAT = 1
"""Bumped when the export recipe changes, so older cached files are not used."""
PREPARED_LEVEL = "ORT_ENABLE_EXTENDED"
"""Optimisations saved in a prepared graph: those that hold on any CPU."""
LOAD_LEVEL = "ORT_ENABLE_LAYOUT"
"""Optimisations applied when a prepared graph is loaded: the CPU-specific layouts (NCHWc)."""


def installed(*modules: str) -> bool:
    """Whether all `modules` can be imported, without importing them (a finder that refuses a
    module, as a broken or hidden package does, counts as absent)."""
    try:
        return all(find_spec(m) is not None for m in modules)
    except (ImportError, ValueError):
        return False


def onnx_runtime_installed() -> bool:
    return installed("onnxruntime")


def _gpu_visible() -> bool:
    """Whether this machine shows a GPU torch could use (device nodes; Apple silicon)."""
    if sys.platform == "darwin" and platform.machine() == "arm64":
        return True
    return any(Path(p).exists() for p in ("/dev/nvidiactl", "/dev/kfd"))


def choose_backend(backend: str | None, device: str | None) -> Backend:
    """The backend for `backend` ("auto", "torch", "onnx"; None: $EPG_BACKEND, else auto) on
    `device` (None: $EPG_DEVICE, else the best one). Never imports torch on a CPU-only machine."""
    wanted = backend or os.environ.get(BACKEND_ENV) or "auto"
    if wanted not in BACKENDS:
        raise EncoderError(f"unknown backend '{wanted}' (choose {', '.join(BACKENDS)})")
    device = device if device is not None else os.environ.get(DEVICE_ENV) or None
    on_cpu = (device is None and not _gpu_visible()) or (device is not None and str(device) == "cpu")
    if wanted == "onnx":
        if not onnx_runtime_installed():
            raise EncoderError("the onnx backend needs ONNX Runtime: pip install 'epg[onnx]'")
        if device is not None and str(device) != "cpu":
            raise EncoderError(f"the onnx backend runs on the CPU, not on '{device}'; use "
                               "backend torch there")
        return "onnx"
    if wanted == "torch" or not onnx_runtime_installed():
        return "torch"
    if on_cpu:
        return "onnx"
    if device is not None:
        return "torch"
    has_gpu = installed("torch") and select_device(None).type != "cpu"
    return "torch" if has_gpu else "onnx"


@dataclass(frozen=True)
class OnnxExport:
    """How to export one network: the module, example inputs, names and dynamic axes."""

    module: Any
    """A torch.nn.Module in eval mode."""
    inputs: tuple[Any, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    dynamic_axes: dict[str, dict[int, str]]


def wrapped(model: Any, forward: Callable[..., Any]) -> Any:
    """A torch module whose forward is `forward(model, *inputs)` (what an export traces): the
    network plus the pre/post-processing that belongs in the ONNX graph."""
    import torch

    class Wrapped(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
            return forward(self.model, *inputs)

    return Wrapped().eval()


def export_key(kind: str, weights: str | Path, **settings: Any) -> dict[str, Any]:
    """The cache key of an exported network: what it is, the weights' SHA-256, its settings."""
    return {"kind": kind, "weights_sha256": file_digest(weights), "opset": OPSET,
            "export_format": EXPORT_FORMAT, **settings}


def onnx_ready(kind: str, key: dict[str, Any]) -> bool:
    """Whether the network `kind` for `key` can run on ONNX Runtime here: exported already, or
    torch is installed to export it."""
    return installed("torch") or file_cached(f"onnx-{kind}", key, ".onnx")


def export_state(kind: str, key: dict[str, Any]) -> dict[str, Any]:
    """Whether the network `kind` for `key` is exported on this machine (`epg weights`): where
    its file is (or will be); when it is there and intact, its size and SHA-256; the SHA-256
    of the torch weights it must come from; whether it does (`matches_weights`: True, an
    export of these weights is here; False, only exports of other weights or settings are,
    listed in `other_exports` with their reason; None, no export at all)."""
    path = entry_path(f"onnx-{kind}", key, ".onnx")
    exported = file_cached(f"onnx-{kind}", key, ".onnx")
    others = other_exports(kind, key)
    return {"network": kind, "exported": exported, "path": str(path),
            "bytes": path.stat().st_size if exported else None,
            "sha256": file_digest(path) if exported else None,
            "weights_sha256": key.get("weights_sha256"),
            "matches_weights": True if exported else (False if others else None),
            "other_exports": others}


def other_exports(kind: str, key: dict[str, Any]) -> list[dict[str, str]]:
    """Exports of the network `kind` in the epg cache made for another key: from other torch
    weights (an upgraded weights package) or other settings (input size, export recipe)."""
    found, wanted = [], json.loads(json.dumps(key))
    for record in sorted(cache_dir().glob(f"onnx-{kind}-*.onnx.json")):
        try:
            stored = json.loads(record.read_text(encoding="utf-8")).get("key", {})
        except (OSError, ValueError, AttributeError):
            continue
        if not isinstance(stored, dict) or stored.get("kind") != kind or stored == wanted:
            continue
        reason = "other weights" if stored.get("weights_sha256") != key.get("weights_sha256") \
            else "other settings"
        found.append({"path": str(record.with_suffix("")), "reason": reason})
    return found


def onnx_model(kind: str, key: dict[str, Any], make: Callable[[], OnnxExport]) -> Path:
    """The ONNX file for `key`, exported from torch (`make()`) the first time on this machine."""

    def produce(path: Path) -> None:
        try:
            import torch
        except ImportError:
            raise EncoderError(f"the {kind} network is not exported yet and its export "
                               f"{TORCH_MISSING} (once; or copy the epg cache from a machine "
                               "that ran `epg weights export`)") from None
        spec = make()
        with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(spec.module, spec.inputs, str(path), dynamo=False,
                              input_names=list(spec.input_names),
                              output_names=list(spec.output_names),
                              dynamic_axes=spec.dynamic_axes, opset_version=OPSET)

    return cached_file(f"onnx-{kind}", key, ".onnx", produce)


def _import_ort() -> Any:
    try:
        import onnxruntime as ort
    except ImportError:
        raise EncoderError("the onnx backend needs ONNX Runtime: pip install 'epg[onnx]'") from None
    return ort


def _session_options(ort: Any) -> Any:
    options = ort.SessionOptions()
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


_THREADS: dict[str, int] = {}


def set_onnx_threads(threads: int | None) -> None:
    """Intra-op threads of every ONNX Runtime session from now on (None: one per core), as
    `epg serve --threads` asks; sessions already made are dropped."""
    if threads is None:
        _THREADS.pop("intra_op", None)
    else:
        _THREADS["intra_op"] = max(1, int(threads))
    onnx_session.cache_clear()


def prepared_model(path: Path) -> Path:
    """`path`'s graph as ONNX Runtime loads it fastest: its machine-independent optimisations
    (ORT_ENABLE_EXTENDED: fusions, constant folding) done once and saved, with the weights in a
    file beside it that ONNX Runtime maps instead of parsing and copying them. Made at first use
    from the export (no torch needed), cached per ONNX Runtime version; the same outputs bit for
    bit (docs/design.md section 23). On MiniLM it cut a session's start from 0.33 to 0.12 s of CPU."""
    ort = _import_ort()
    key = {"kind": "onnx-prepared", "source_sha256": file_digest(path),
           "onnxruntime": ort.__version__, "level": PREPARED_LEVEL}

    def produce(out: Path) -> None:
        options = _session_options(ort)
        options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, PREPARED_LEVEL)
        options.optimized_model_filepath = str(out)
        options.add_session_config_entry(
            "session.optimized_model_external_initializers_file_name", out.name + ".data")
        options.add_session_config_entry(
            "session.optimized_model_external_initializers_min_size_in_bytes", "1024")
        ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])

    return cached_file("onnx-prepared", key, ".onnx", produce, companions=(".data",))


@lru_cache(maxsize=8)
def onnx_session(path: str) -> Any:
    """An ONNX Runtime CPU session for the export `path` (its prepared form, `prepared_model`,
    when the cache can hold it), shared within the process.

    Sequential execution, one intra-op thread per core that sleeps instead of spinning when
    idle: spinning doubled the CPU of each call on a loaded 2-core machine."""
    ort = _import_ort()
    try:
        model, level = prepared_model(Path(path)), LOAD_LEVEL
    except EpgError:
        model, level = Path(path), "ORT_ENABLE_ALL"
    options = _session_options(ort)
    options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, level)
    options.intra_op_num_threads = _THREADS.get("intra_op", 0)
    try:
        return ort.InferenceSession(str(model), sess_options=options,
                                    providers=["CPUExecutionProvider"])
    except Exception as exc:  # a damaged file that still matched its record: say where it is
        raise EncoderError(f"ONNX Runtime cannot load this file ({str(exc)[:200]}); delete it "
                           "and it is made again", model) from None


def run_onnx(path: Path, inputs: dict[str, NDArray[Any]]) -> NDArray[np.float32]:
    """The first output of the network in `path` for `inputs`, as float32."""
    out = onnx_session(str(path)).run(None, inputs)[0]
    return np.asarray(out, dtype=np.float32)


def example_input(shape: Sequence[int]) -> torch.Tensor:
    """A float32 example input of `shape` for an export (its values do not matter)."""
    import torch

    return torch.zeros(tuple(int(s) for s in shape), dtype=torch.float32)
