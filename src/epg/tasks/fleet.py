"""A fleet's sessions in one map: build every robot's session on a Ray cluster in parallel,
then merge them aligned, as a chain of `epg merge --align` would.

`build_fleet(sessions, output, settings, FleetSettings(address=...))` is `epg fleet`. A session is a dataset
`epg build` reads (a folder, a ROS bag), a live map `DIR/NAME.epg` whose journal is compacted
first (`epg compact`), or a map already built. Each session to build or compact is one Ray task
(one CPU, or one GPU where the cluster has GPUs), retried by Ray when its worker dies; the
session maps are written to `sessions_dir` (a shared file system, like the datasets).

All sessions must be comparable, so the driver pins the encoders (names resolved here, not
on each node) and, for a VLAD localization encoder without `--vocab`, fits one vocabulary and
PCA on frames spread over every dataset session (`epg fit-vocab`) before any is built.

The merge runs on the driver: the first session is the reference; each pending session is
aligned to the map merged so far (`align_sessions`, refused unless the sessions overlap) and
merged into it, in passes until no pending session aligns, so a session that overlaps only a
later one still finds its place. Sessions that never align are left out and reported (or
refused with `require_all`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from epg.errors import EpgError
from epg.graph.epg import STORED_INDEX_PREFIX, EmbeddingPoseGraph
from epg.graph.storage import is_map_file, load_map, read_header, save_map
from epg.io.atomic import check_output
from epg.mapping import build, distributed
from epg.mapping.build import BuildSettings
from epg.mapping.merge import merge_maps
from epg.mapping.sampler import Policy
from epg.mapping.vocab import main as fit_vocabulary
from epg.tasks.align import Alignment, align_sessions
from epg.tasks.index import store_indexes
from epg.tasks.live import compact_live_map
from epg.tasks.settings import FleetSettings
from epg.tasks.verdict import calibrate_and_store

MAP_SUFFIX = ".epg"
VOCAB_NAME = "vocab.safetensors"
VOCAB_IMAGES = 200
POLL_S = 1.0


@dataclass
class FleetSession:
    """One session of a fleet: where it came from, its map and what the merge did with it."""

    name: str
    source: Path
    map_path: Path
    nodes: int = 0
    seconds: float = 0.0
    """Wall-clock seconds its build (or compaction) took on the cluster; 0 for a built map."""
    state: str = "pending"
    """`reference`, `merged` (aligned into the map) or `left out`."""
    reason: str = ""
    alignment: Alignment | None = None

    def to_json(self) -> dict[str, Any]:
        out = {"name": self.name, "source": str(self.source), "map": str(self.map_path),
               "nodes": self.nodes, "seconds": round(self.seconds, 3), "state": self.state}
        if self.reason:
            out["reason"] = self.reason
        if self.alignment is not None:
            out["transform"] = np.asarray(self.alignment.transform).tolist()
            out["verdict"] = self.alignment.verdict
        return out


@dataclass
class FleetResult:
    graph: EmbeddingPoseGraph
    sessions: list[FleetSession]
    build_s: float = 0.0
    """Wall-clock seconds from submitting the sessions to the last one built."""
    merge_s: float = 0.0
    vocab: Path | None = None
    notes: list[str] = field(default_factory=list)


def is_map(path: Path) -> bool:
    return path.suffix == MAP_SUFFIX and path.is_file()


def is_live_map(path: Path) -> bool:
    """A map made by a live ingest (it has a `build.live` record)."""
    build_record = read_header(path)[1].get("build")
    return isinstance(build_record, dict) and "live" in build_record


def fleet_sessions(sources: Sequence[str | Path], sessions_dir: Path) -> list[FleetSession]:
    """The sessions, in order, each with the map it ends as (a built or live map: itself)."""
    if not sources:
        raise EpgError("a fleet needs at least one session")
    out = []
    for i, source in enumerate(Path(s) for s in sources):
        if not source.exists():
            raise EpgError("no such session (a dataset, a bag or a map)", source)
        name = f"{i:02d}-{source.stem}"
        out.append(FleetSession(name, source, source if is_map(source) else sessions_dir / f"{name}.epg"))
    return out


def pinned_settings(settings: BuildSettings, datasets: Sequence[Path], sessions_dir: Path,
                    log: Callable[[str], None]) -> BuildSettings:
    """`settings` with the encoders resolved here (every node builds with the same ones) and,
    for a VLAD localization encoder without a vocabulary, one fitted on all the datasets."""
    encoders, _ = build.create_map_encoders(settings.semantic, settings.localization, settings.vocab,
                                            settings.device, settings.allow_download, progress=False)
    semantic, localization = (encoders.get(m) for m in ("semantic", "localization"))
    pinned = replace(settings, ray=None, ray_workers=None, allow_download=False,
                     semantic=semantic.name if semantic else "none",
                     localization=localization.name if localization else "none")
    if settings.vocab is not None or not datasets or not getattr(localization, "needs_prior_fit", False):
        return pinned
    vocab = sessions_dir / VOCAB_NAME
    fit_vocabulary(datasets, vocab, str(pinned.localization), VOCAB_IMAGES, settings.frames,
                   settings.format, settings.device, log=log, reader_options=settings.reader_options)
    return replace(pinned, vocab=vocab)


def build_session(source: Path, output: Path, settings: BuildSettings) -> tuple[int, float]:
    """Build (or compact, for a live map) one session where this runs; (nodes, seconds)."""
    t0 = time.perf_counter()
    if is_map(source):
        compact_live_map(source)
        return len(load_map(source)), time.perf_counter() - t0
    result = build.main([source], output, settings, progress=False, before_save=store_verdict)
    return len(result.graph), time.perf_counter() - t0


def store_verdict(graph: EmbeddingPoseGraph) -> None:
    """Calibrate and keep the map's known/unknown thresholds, as `epg build` does."""
    calibrate_and_store(graph)


def build_sessions(sessions: Sequence[FleetSession], settings: BuildSettings,
                   log: Callable[[str], None]) -> float:
    """Build the sessions on the connected Ray cluster in parallel, one task each; the wall
    time. A built map is read as it is; a session that fails names itself in the error."""
    ray = distributed.import_ray()
    gpus = 1.0 if ray.cluster_resources().get("GPU", 0) else 0.0
    task = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=distributed.RETRIES)(build_session)
    runtime = replace(settings, device=settings.device or ("cuda" if gpus else None))
    t0 = time.perf_counter()
    pending = {}
    for s in sessions:
        if is_map(s.source) and not is_live_map(s.source):
            s.nodes = len(load_map(s.source))
        else:
            pending[task.remote(s.source, s.map_path, runtime)] = s
    total = len(pending)
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
        for ref in done:
            s = pending.pop(ref)
            try:
                s.nodes, s.seconds = ray.get(ref)
            except ray.exceptions.RayError as exc:
                cause = getattr(exc, "cause", None) or exc
                raise EpgError(f"session {s.name} ({s.source}): {cause}") from None
            log(f"built {total - len(pending)}/{total}: {s.name}, {s.nodes} nodes in {s.seconds:.1f} s")
    return time.perf_counter() - t0


def finish_merged(merged: EmbeddingPoseGraph, log: Callable[[str], None]) -> None:
    """What a merged map needs before it is used or written (`epg merge`, `epg fleet`): the
    stored search indexes it dropped rebuilt, and its known/unknown thresholds calibrated on
    its nodes."""
    dropped = merged.build["merged"]["dropped_extras"]
    if any(name.startswith(STORED_INDEX_PREFIX) for name in dropped):
        log("the inputs' stored search indexes describe their old nodes: rebuilding them")
        for stored in store_indexes(merged, "auto"):
            log(stored.describe())
    others = [n for n in dropped if not n.startswith(STORED_INDEX_PREFIX)]
    if others:
        log(f"not kept (they differ between the maps): {', '.join(others)}")
    calibrate_and_store(merged)


def merge_sessions(sessions: Sequence[FleetSession], scale: bool = False, unverified: bool = False,
                   policy: Policy = "latest", log: Callable[[str], None] | None = None
                   ) -> EmbeddingPoseGraph:
    """Merge the sessions' maps aligned into the first's frame (see the module's docstring);
    each session's `state`, `reason` and `alignment` say what happened to it."""
    say = log or (lambda _m: None)
    reference, *rest = sessions
    merged = load_map(reference.map_path, verify=True)
    reference.state = "reference"
    pending = list(rest)
    while pending:
        still = []
        for s in pending:
            graph = load_map(s.map_path, verify=True)
            try:
                s.alignment = align_sessions(graph, merged, scale=scale).require_overlap(unverified)
            except EpgError as exc:
                s.reason = str(exc)
                still.append(s)
                continue
            merged = merge_maps(merged, graph, policy=policy, transform_b=s.alignment.transform,
                                alignment=s.alignment.to_json())
            finish_merged(merged, say)
            s.state, s.reason = "merged", ""
            say(f"merged {s.name}: {len(merged)} nodes ({s.alignment.agreeing} of "
                f"{s.alignment.bundles} bundles agree)")
        if len(still) == len(pending):
            break
        pending = still
    for s in pending:
        s.state = "left out"
        say(f"warning: left out {s.name}: {s.reason}")
    return merged


def build_fleet(sources: Sequence[str | Path], output: str | Path, settings: BuildSettings | None = None,
                fleet: FleetSettings | None = None, *,
                log: Callable[[str], None] | None = None) -> FleetResult:
    """What `epg fleet` does: build the `sources` with `settings` on the Ray cluster at
    `fleet.address` (as `distributed.connect`), merge them aligned (`settings.policy` decides a
    cell two sessions share) and write the map to `output`; the session maps go to
    `fleet.sessions_dir` (default OUTPUT's name + `.sessions/`)."""
    say = log or (lambda _m: None)
    s, f = settings or BuildSettings(), fleet or FleetSettings()
    folder = Path(f.sessions_dir) if f.sessions_dir is not None else Path(output).with_suffix(".sessions")
    check_output(output, list(sources), what="map", replaceable=is_map_file)
    folder.mkdir(parents=True, exist_ok=True)
    sessions = fleet_sessions(sources, folder)
    datasets = [x.source for x in sessions if not is_map(x.source)]
    pinned = pinned_settings(s, datasets, folder, say)
    started = distributed.connect(f.address or None)
    try:
        build_s = build_sessions(sessions, pinned, say)
    finally:
        if started:
            distributed.shutdown()
    t0 = time.perf_counter()
    graph = merge_sessions(sessions, f.align_scale, f.unverified, cast(Policy, s.policy), say)
    left = [x for x in sessions if x.state == "left out"]
    if left and f.require_all:
        raise EpgError(f"{len(left)} of {len(sessions)} sessions do not align with the others: "
                       + "; ".join(f"{x.name}: {x.reason}" for x in left))
    graph.build["fleet"] = {"sessions": [x.to_json() for x in sessions]}
    save_map(graph, output)
    vocab = Path(pinned.vocab) if pinned.vocab is not None else None
    return FleetResult(graph, sessions, build_s, time.perf_counter() - t0, vocab)
