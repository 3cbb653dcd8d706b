"""The encoding stage of a build on a Ray cluster (Ray Data batch inference).

`ray_encode_stage(...)` returns an `EncodeStage` for `build_map`: the node frames become a
Ray dataset of batches (each item one batch of plan rows, the same batches as a local build),
and `map_batches` runs them through a pool of encoder actors, one GPU each when the cluster
has GPUs, one CPU each otherwise. Each actor rebuilds the driver's encoders from their config
and fitted state (the vocabulary fitted on the driver), reads its frames itself (the dataset
must be reachable from every node: a shared file system), and returns raw features; the
driver orders them by batch and fits the projection, so the map equals the local build.
Relative dataset paths are read from the driver's working directory, which the actors enter
(the same path on every node).

Each result carries the frame ids (sequence, frame index) it encoded, and the driver checks
that every batch came back exactly once with exactly its plan rows: an actor killed mid-batch
is restarted and its batch rerun by Ray (`RETRIES` times at most, then the build fails with
that count), never dropped or written twice.

Ray is optional (`pip install 'epg[ray]'`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.encoders.base import Encoder, encoder_class
from epg.errors import EpgError
from epg.mapping.builder import BuildReport, EncodeStage, NodePlan, SequenceInput

RETRIES = 3
"""Restarts of a dead encoder actor and reruns of the batch it held (Ray's `max_restarts` and
`max_task_retries`): a killed worker or node is retried, a batch that kills every actor fails."""

INSTALL_HINT = "Ray is not installed; install it with: pip install 'epg[ray]' (or pip install 'ray[data]')"


def import_ray() -> Any:
    """The `ray` module, or a clear error saying what to install."""
    try:
        import ray
        import ray.data
    except ImportError:
        raise EpgError(INSTALL_HINT) from None
    return ray


def connect(address: str | None = None, **init_options: Any) -> bool:
    """Join the Ray cluster at `address` (`auto`: the one `ray start` made on this machine's
    cluster; `local`: start one in this process; None: Ray's default, an existing cluster
    or else a local one) unless Ray is already initialised. Returns True when this call
    initialised Ray (so the caller shuts it down)."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    try:
        if address == "local":
            ray.init(address="local", include_dashboard=False, **init_options)
        else:
            ray.init(address=address, **init_options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise EpgError(f"cannot connect to the Ray cluster at '{address}' ({exc}); start one "
                       "with 'ray start --head' or pass --ray local") from None
    return True


def shutdown() -> None:
    """Stop the Ray connection (and the local cluster `connect` started)."""
    import_ray().shutdown()


class _EncoderActor:
    """One encoder replica: rebuilds the encoders and reads the frames of the batches it gets."""

    def __init__(self, encoders: dict[str, tuple[dict[str, Any], dict[str, NDArray[Any]]]],
                 inputs: list[SequenceInput], frames: list[tuple[int, int]], batch_size: int,
                 device: str | None, cwd: str) -> None:
        if os.path.isdir(cwd):
            os.chdir(cwd)
        self.encoders: dict[str, Encoder] = {}
        runtime = {"device": device} if device else {}
        for modality, (description, state) in encoders.items():
            encoder = encoder_class(description["name"]).from_config(dict(description["config"]), **runtime)
            encoder.load_state_dict(state)
            self.encoders[modality] = encoder
        self.inputs, self.frames, self.batch_size = inputs, frames, batch_size

    def __call__(self, batch: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
        out: dict[str, list[NDArray[Any]]] = {"batch": [], "frames": []}
        for b in np.asarray(batch["batch"]).tolist():
            rows = self.frames[b * self.batch_size:(b + 1) * self.batch_size]
            out["frames"].append(np.asarray(rows, np.int64))
            images = [self.inputs[s].sequence.frame(i).image() for s, i in rows]
            for modality, encoder in self.encoders.items():
                t0 = time.perf_counter()
                out.setdefault(modality, []).append(np.asarray(encoder.map_features(images), np.float32))
                out.setdefault(f"seconds/{modality}", []).append(np.float64(time.perf_counter() - t0))
            out["batch"].append(np.int64(b))
        return {k: np.array(v, dtype=object) if k in self.encoders or k == "frames" else np.stack(v)
                for k, v in out.items()}


@dataclass
class RayStage:
    """An EncodeStage on the connected Ray cluster with `workers` encoder actors."""

    workers: int | None = None
    """Actors; default one per GPU, else one per CPU of the cluster."""
    device: str | None = None
    progress: bool = True

    def resources(self) -> tuple[int, float, float]:
        """(actors, GPUs per actor, CPUs per actor) for the connected cluster."""
        ray = import_ray()
        cluster = ray.cluster_resources()
        gpus, cpus = int(cluster.get("GPU", 0)), int(cluster.get("CPU", 1))
        if gpus:
            return self.workers or gpus, 1.0, 1.0
        return max(1, self.workers or cpus), 0.0, 1.0

    def __call__(self, inputs: Sequence[SequenceInput], plan: NodePlan, encoders: Mapping[str, Encoder],
                 batch_size: int, progress: bool, report: BuildReport,
                 ) -> dict[str, list[NDArray[np.float32]]]:
        ray = import_ray()
        n = plan.poses.shape[0]
        batches = math.ceil(n / batch_size)
        actors, gpus, cpus = self.resources()
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = progress and self.progress
        context.raise_original_map_exception = True
        frames = [(int(s), int(i)) for s, i in zip(plan.sequence, plan.frame_index)]
        saved = {m: (e.describe(), e.state_dict()) for m, e in encoders.items()}
        device = self.device or ("cuda" if gpus else None)
        dataset = ray.data.from_items([{"batch": b} for b in range(batches)],
                                      override_num_blocks=min(batches, 4 * actors))
        encoded = dataset.map_batches(
            _EncoderActor, batch_size=1, concurrency=min(actors, batches), num_gpus=gpus,
            num_cpus=cpus, max_restarts=RETRIES, max_task_retries=RETRIES,
            fn_constructor_kwargs={"encoders": saved, "inputs": list(inputs), "frames": frames,
                                   "batch_size": batch_size, "device": device, "cwd": os.getcwd()})
        t0 = time.perf_counter()
        results: dict[int, dict[str, NDArray[np.float32]]] = {}
        seconds = dict.fromkeys(encoders, 0.0)
        for row in rows_or_error(encoded):
            b = int(row["batch"])
            check_batch_frames(b, np.asarray(row["frames"]), frames, batch_size, b in results)
            results[b] = {m: np.asarray(row[m], np.float32) for m in encoders}
            for m in encoders:
                seconds[m] += float(row[f"seconds/{m}"])
        report.decode_s = time.perf_counter() - t0
        if sorted(results) != list(range(batches)):
            raise EpgError(f"the Ray encoding stage returned {len(results)} of {batches} batches")
        report.encode_s.update(seconds)
        return {m: [results[b][m] for b in range(batches)] for m in encoders}


def rows_or_error(dataset: Any) -> Iterator[dict[str, Any]]:
    """The dataset's rows; an EpgError raised on the cluster (a frame a node cannot read)
    comes back as itself, one line, not as Ray's wrapped traceback."""
    ray = import_ray()
    try:
        yield from dataset.iter_rows()
    except ray.exceptions.RayError as exc:
        cause: BaseException | None = exc
        for _ in range(8):
            if cause is None or (isinstance(cause, EpgError)
                                 and not isinstance(cause, ray.exceptions.RayError)):
                break
            cause = getattr(cause, "cause", None) or cause.__cause__
        if cause is None:
            raise
        raise EpgError(f"on the Ray cluster: {cause}") from None


def check_batch_frames(batch: int, got: NDArray[np.int64], frames: Sequence[tuple[int, int]],
                       batch_size: int, seen: bool) -> None:
    """Raise unless batch `batch` arrives for the first time with exactly its plan's frame ids
    (sequence, frame index), so no frame of a retried batch is lost, duplicated or swapped."""
    want = np.asarray(frames[batch * batch_size:(batch + 1) * batch_size], np.int64).reshape(-1, 2)
    if seen:
        raise EpgError(f"the Ray encoding stage returned batch {batch} twice")
    if not np.array_equal(np.asarray(got, np.int64).reshape(-1, 2), want):
        raise EpgError(f"the Ray encoding stage returned other frames for batch {batch} than "
                       "the plan's")


def ray_encode_stage(workers: int | None = None, device: str | None = None) -> EncodeStage:
    """The encoding stage on the connected Ray cluster (call `connect` first)."""
    import_ray()
    return RayStage(workers=workers, device=device)
