"""Build an EPG from posed sequences (paper Sec. III-B).

Two passes, so the encoders run once per stored node and never on a frame that a later visit
replaces:

1. pose pass: every pose streams through the CellSampler in time order (no image decoded);
   the writes that hold their cells at the end are the nodes;
2. encoding pass: the node frames are decoded in time order and encoded in batches by each
   encoder (after `fit_prior` on a sample of node frames for encoders with a vocabulary, and
   with `fit_map` on all node features for encoders with a map-level projection).

Several sequences make one map: each gets a world offset, and each starts later in sampler
time than the previous one ended, so a shared cell follows the newest sequence under `latest`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from tqdm import tqdm

from epg import checks
from epg.data.frame import PosedSequence
from epg.data.fusion import scene_cloud_for
from epg.encoders.base import Encoder, EncoderTimer
from epg.encoders.choice import choose_encoders
from epg.errors import ConfigError, DatasetError, EpgError
from epg.geometry.grid import Grid, GridConfig
from epg.geometry.points import SceneCloud, merge_clouds
from epg.geometry.poses import normalize_vector, translation
from epg.graph.assemble import assemble_graph
from epg.graph.epg import HELD_OUT_BUNDLE, EmbeddingPoseGraph
from epg.mapping.heldout import held_out_arrays, pick_held_out
from epg.mapping.sampler import (
    DEFAULT_POLICY,
    MIN_REVISIT_S,
    POLICIES,
    POSE_CHUNK,
    CellSampler,
    Policy,
    SamplerStats,
    final_selection,
)
from epg.mapping.settings import PRIOR_FIT_FRAMES
from epg.presets import Environment, resolve_environment


@dataclass(frozen=True)
class BuildConfig:
    """Everything that decides which frames become nodes and how they are joined."""

    grid: GridConfig = field(default_factory=GridConfig)
    min_revisit_s: float = MIN_REVISIT_S
    policy: Policy = DEFAULT_POLICY
    edge_max_angle_deg: float | None = None
    """Spatial edges join nodes whose directions differ by at most this; default 2 cells."""
    prior_fit_frames: int = PRIOR_FIT_FRAMES
    """Node frames (evenly spaced) that fit a vocabulary for encoders that need one."""
    environment: str = "indoor"
    """The `epg.presets` environment the map is for (its vote sigma and thresholds)."""

    def __post_init__(self) -> None:
        if not isinstance(self.grid, GridConfig):
            raise ConfigError(f"grid must be a GridConfig, got {type(self.grid).__name__}")
        object.__setattr__(self, "min_revisit_s", checks.non_negative("min_revisit_s", self.min_revisit_s))
        if self.policy not in POLICIES:
            raise ConfigError(f"policy must be one of {', '.join(POLICIES)}, got {self.policy!r}")
        if self.edge_max_angle_deg is not None:
            checks.in_range("edge_max_angle_deg", self.edge_max_angle_deg, 0, 180)
        checks.count("prior_fit_frames", self.prior_fit_frames)

    @property
    def edge_angle_deg(self) -> float:
        if self.edge_max_angle_deg is not None:
            return self.edge_max_angle_deg
        return 2.0 * max(self.grid.dtheta_deg, self.grid.dphi_deg)

    def to_dict(self) -> dict[str, Any]:
        return {"grid": self.grid.to_dict(), "min_revisit_s": self.min_revisit_s,
                "policy": self.policy, "edge_max_angle_deg": self.edge_angle_deg,
                "prior_fit_frames": self.prior_fit_frames, "environment": self.environment}


DEFAULT_UP = (0.0, 0.0, 1.0)
UP_AGREEMENT_DEG = 5.0


def world_up(ups: Sequence[ArrayLike | None], override: ArrayLike | None = None
             ) -> tuple[tuple[float, float, float], str]:
    """The up vector of a map of several datasets and where it came from.

    `override` (the user's `--up`) wins; else the datasets' own up vectors (given in the map's
    world), which must agree within `UP_AGREEMENT_DEG` (measured gravity differs a little
    between recordings of one place; their mean is used); else +z, said so. Every build,
    evaluation and sweep takes the up vector from here.
    """
    if override is not None:
        return _unit3(override), "given"
    given = [np.asarray(_unit3(u)) for u in ups if u is not None]
    if not given:
        return DEFAULT_UP, "default +z; the dataset defines none, set --up"
    mean = np.mean(given, axis=0)
    worst = max(float(np.degrees(np.arccos(np.clip(u @ given[0], -1.0, 1.0)))) for u in given)
    if worst > UP_AGREEMENT_DEG or np.linalg.norm(mean) < 1e-6:
        raise EpgError(f"the datasets define up vectors {worst:.1f} deg apart; pass --up X,Y,Z")
    return _unit3(mean), "dataset" if len(given) == 1 else f"mean of {len(given)} datasets"


def _unit3(v: ArrayLike) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in normalize_vector(np.asarray(v, dtype=np.float64).reshape(3), "up"))
    return x, y, z


@dataclass
class SequenceInput:
    """One sequence of a build: its frames range and where it sits in the map's world."""

    sequence: PosedSequence
    name: str = ""
    """Default: the dataset folder's name, as `epg build` names it."""
    frames: slice | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


def inputs_up(inputs: Sequence[SequenceInput], override: ArrayLike | None = None
              ) -> tuple[tuple[float, float, float], str]:
    """`world_up` of the inputs' sequences (offsets translate, so their up is the map's)."""
    return world_up([item.sequence.up for item in inputs], override)


def inputs_environment(inputs: Sequence[SequenceInput], override: str | None = None
                       ) -> tuple[Environment, str]:
    """The `epg.presets` environment of the inputs (what their readers declare, or
    `override`) and where it came from."""
    return resolve_environment([item.sequence.environment for item in inputs], override)


def default_build_config(inputs: Sequence[SequenceInput], up: ArrayLike | None = None,
                         environment: str | None = None, **settings: Any) -> BuildConfig:
    """The build configuration the CLI uses for these inputs: their up vector (see `world_up`),
    their environment's presets (`inputs_environment`: the cell size) and the default angular
    cells, with `settings` (BuildConfig fields, or `dl`, `dtheta_deg`, `dphi_deg` for the grid;
    None means the default) applied on top."""
    env = inputs_environment(inputs, environment)[0]
    grid_fields = {k: settings.pop(k) for k in ("dl", "dtheta_deg", "dphi_deg") if k in settings}
    grid_fields = {k: v for k, v in grid_fields.items() if v is not None}
    grid_fields.setdefault("dl", env.dl)
    grid = GridConfig(**grid_fields, up=inputs_up(inputs, up)[0])
    return BuildConfig(grid=grid, environment=env.name, **settings)


def inputs_scene_cloud(inputs: Sequence[SequenceInput], voxel: float = 0.05, **fuse: Any) -> SceneCloud:
    """One scene cloud of a map's inputs in the map's world (each sequence's mesh or fused
    depth within its frame range, moved by its offset; several are re-averaged on `voxel`)."""
    clouds = [scene_cloud_for(item.sequence, voxel=voxel, offset=item.offset, frames=item.frames,
                              **fuse) for item in inputs]
    return clouds[0] if len(clouds) == 1 else merge_clouds(clouds, voxel)


@dataclass
class NodePlan:
    """The frames that become nodes, in time order, with what the graph needs of them."""

    sequence: NDArray[np.int16]
    frame_index: NDArray[np.int32]
    timestamps: NDArray[np.float64]
    poses: NDArray[np.float64]
    keys: NDArray[np.int64]
    scores: NDArray[np.float32]
    arc_length: NDArray[np.float64]
    stats: SamplerStats
    frames_per_sequence: list[int]


@dataclass
class BuildReport:
    """Wall-clock figures of a build: printed, never stored in the map (maps are reproducible)."""

    pose_pass_s: float = 0.0
    encode_s: dict[str, float] = field(default_factory=dict)
    fit_s: dict[str, float] = field(default_factory=dict)
    decode_s: float = 0.0
    total_s: float = 0.0


def plan_nodes(inputs: Sequence[SequenceInput], config: BuildConfig) -> NodePlan:
    """Pose pass: stream all poses through the sampler and keep the final write of each cell."""
    grid = Grid(config.grid)
    sampler = CellSampler(grid, config.min_revisit_s, config.policy)
    writes = []
    seq_of, index_of, time_of, pose_of, arc_of = [], [], [], [], []
    frames_per_sequence = []
    base = 0
    clock = 0.0
    for s, item in enumerate(inputs):
        table = item.sequence.pose_table().select(item.frames)
        n = len(table)
        frames_per_sequence.append(n)
        if n == 0:
            continue
        poses = translation(item.offset) @ table.poses
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        shift = clock - table.timestamps[0]
        for a in range(0, n, POSE_CHUNK):
            b = min(a + POSE_CHUNK, n)
            writes += sampler.push(poses[a:b], table.timestamps[a:b] + shift,
                                   np.arange(base + a, base + b))
        writes += sampler.reset_visit()
        clock = table.timestamps[-1] + shift + config.min_revisit_s + 1.0
        seq_of.append(np.full(n, s, np.int16))
        index_of.append(table.indices.astype(np.int32))
        time_of.append(table.timestamps)
        pose_of.append(poses)
        arc_of.append(np.concatenate(([0.0], np.cumsum(steps))))
        base += n
    writes += sampler.close()
    chosen = np.array(sorted(w.frame for w in final_selection(writes).values()), dtype=np.int64)

    def cat(parts: list[NDArray[Any]], empty_shape: tuple[int, ...], dtype: Any) -> NDArray[Any]:
        return np.concatenate(parts)[chosen] if parts else np.zeros(empty_shape, dtype)

    poses = cat(pose_of, (0, 4, 4), np.float64)
    keys = grid.pose_keys(poses)
    return NodePlan(
        sequence=cat(seq_of, (0,), np.int16), frame_index=cat(index_of, (0,), np.int32),
        timestamps=cat(time_of, (0,), np.float64), poses=poses, keys=keys,
        scores=grid.centering_scores(poses[:, :3, 3], poses[:, :3, 2], keys).astype(np.float32),
        arc_length=cat(arc_of, (0,), np.float64), stats=sampler.stats,
        frames_per_sequence=frames_per_sequence)


def image_batches(loaders: Sequence[Callable[[], NDArray[np.uint8]]],
                  batch_size: int) -> Iterator[list[NDArray[np.uint8]]]:
    """Images in batches, decoded by a small thread pool (cv2 releases the GIL)."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        for a in range(0, len(loaders), batch_size):
            yield list(pool.map(lambda load: load(), loaders[a:a + batch_size]))


def _decode_batches(inputs: Sequence[SequenceInput], plan: NodePlan, rows: NDArray[np.int64],
                    batch_size: int) -> Iterator[list[NDArray[np.uint8]]]:
    """RGB images of plan rows in batches."""
    loaders = [inputs[int(plan.sequence[r])].sequence.frame(int(plan.frame_index[r])).image
               for r in rows.tolist()]
    return image_batches(loaders, batch_size)


EncodeStage = Callable[[Sequence[SequenceInput], NodePlan, Mapping[str, Encoder], int, bool, BuildReport],
                      dict[str, list[NDArray[np.float32]]]]
"""Runs `map_features` of every encoder over all node frames (in plan order, in batches of
`batch_size`) and returns the raw features per modality; fills `report.encode_s`/`decode_s`."""


def encode_locally(inputs: Sequence[SequenceInput], plan: NodePlan, encoders: Mapping[str, Encoder],
                   batch_size: int, progress: bool, report: BuildReport,
                   ) -> dict[str, list[NDArray[np.float32]]]:
    """The encoding stage in this process: decode node frames in batches, encode each batch."""
    n = plan.poses.shape[0]
    features: dict[str, list[NDArray[np.float32]]] = {m: [] for m in encoders}
    timers = {m: EncoderTimer() for m in encoders}
    bar = tqdm(total=n, desc="encoding nodes", unit="img", disable=not progress, leave=False)
    t_decode = time.perf_counter()
    for images in _decode_batches(inputs, plan, np.arange(n), batch_size):
        report.decode_s += time.perf_counter() - t_decode
        for modality, encoder in encoders.items():
            with timers[modality]:
                features[modality].append(np.asarray(encoder.map_features(images), np.float32))
        bar.update(len(images))
        t_decode = time.perf_counter()
    bar.close()
    for modality in encoders:
        report.encode_s[modality] = report.encode_s.get(modality, 0.0) + timers[modality].seconds
    return features


def held_out_extras(inputs: Sequence[SequenceInput], plan: NodePlan, encoders: Mapping[str, Encoder],
                    batch_size: int) -> dict[str, NDArray[Any]]:
    """The build's held-out frames (`epg.mapping.heldout`) encoded by its fitted localization
    encoder, as map extras; {} without a localization encoder or a run of frames to hold out."""
    encoder = encoders.get("localization")
    if encoder is None:
        return {}
    runs = pick_held_out([(i.sequence, i.frames, i.offset) for i in inputs], plan.sequence, plan.frame_index)
    if not runs:
        return {}
    loaders = [inputs[run.sequence].sequence.frame(int(i)).image for run in runs for i in run.frame_index]
    embeddings = [np.asarray(encoder.encode(images), np.float32)
                  for images in image_batches(loaders, batch_size)]
    return held_out_arrays(runs, np.concatenate(embeddings))


def empty_build_reason(inputs: Sequence[SequenceInput]) -> str:
    """Why a build has no node: no input, every pose unusable, or a frame range past the end."""
    if not inputs:
        return "no sequence to build a map from"
    parts = []
    for item in inputs:
        seq = item.sequence
        usable = len(seq.pose_table())
        if item.frames is not None and usable:
            start, stop = item.frames.start, item.frames.stop
            parts.append(f"frames {'' if start is None else start}:{'' if stop is None else stop} hold no "
                         f"usable pose (the sequence has {seq.num_frames} frames)")
        elif usable == 0:
            parts.append(f"none of its {seq.num_frames} poses is usable"
                         + (f" (first: {seq.skipped[0].reason})" if seq.skipped else ""))
    return "the map would have no nodes: " + ("; ".join(parts) or "no frame was selected")


def sequence_span(item: SequenceInput) -> dict[str, list[Any]]:
    """The frames a map used of a sequence: `frames` [start, stop) resolved against the
    sequence (a bag's too), `time_span_s` [first, last] timestamp of its usable frames."""
    start, stop, _ = (item.frames or slice(None)).indices(item.sequence.num_frames)
    times = item.sequence.pose_table().select(item.frames).timestamps
    span = [float(times.min()), float(times.max())] if len(times) else [None, None]
    return {"frames": [start, stop], "time_span_s": span}


def fit_priors(inputs: Sequence[SequenceInput], plan: NodePlan, encoders: Mapping[str, Encoder],
               config: BuildConfig, batch_size: int, report: BuildReport,
               say: Callable[[str], None]) -> int:
    """Fit the vocabulary of every encoder that needs one and has none, on node frames evenly
    spaced over the plan; returns how many frames the largest fit used."""
    n, prior_frames = plan.poses.shape[0], 0
    for modality, encoder in encoders.items():
        if encoder.needs_prior_fit and not encoder.is_fitted and n:
            rows = np.unique(np.linspace(0, n - 1, min(n, config.prior_fit_frames)).astype(np.int64))
            say(f"fitting the {encoder.name} vocabulary on {len(rows)} node frames")
            images = [im for batch in _decode_batches(inputs, plan, rows, batch_size) for im in batch]
            t0 = time.perf_counter()
            encoder.fit_prior(images)
            report.fit_s[modality] = time.perf_counter() - t0
            prior_frames = max(prior_frames, len(rows))
    return prior_frames


def build_map(inputs: Sequence[SequenceInput], encoders: Mapping[str, Encoder] | None = None,
              config: BuildConfig | None = None, batch_size: int = 16, progress: bool = True,
              log: Callable[[str], None] | None = None, encode_stage: EncodeStage | None = None,
              ) -> tuple[EmbeddingPoseGraph, BuildReport]:
    """Build a map of `inputs` with one encoder per modality (`semantic`, `localization`).

    Without `encoders`, the defaults of `epg.encoders.choice` (the best this machine has);
    without `config`, the inputs' own defaults (`default_build_config`: the datasets' up
    vector and environment presets, as `epg build` does). `encode_stage`: where node frames
    are encoded (default here; `epg.mapping.distributed` runs it on a Ray cluster). The pose
    pass, vocabulary fit, projection fit and the graph stay in this process, so the map is the
    same wherever the frames were encoded.
    """
    if encoders is None:
        encoders, choices = choose_encoders()
        for c in choices:
            (log or (lambda _m: None))(f"{c.modality} encoder: {c.name} ({c.reason})")
    config = config if config is not None else default_build_config(inputs)
    for modality, encoder in encoders.items():
        if encoder.modality != modality:
            raise ValueError(f"encoder '{encoder.name}' is a {encoder.modality} encoder, "
                             f"not {modality}")
    report = BuildReport()
    start = time.perf_counter()
    plan = plan_nodes(inputs, config)
    report.pose_pass_s = time.perf_counter() - start
    n = plan.poses.shape[0]
    if n == 0:
        raise DatasetError(empty_build_reason(inputs), inputs[0].sequence.root if inputs else None)
    say = log or (lambda _msg: None)
    say(f"{plan.stats.frames} frames, {plan.stats.visits} cell visits -> {n} nodes to encode")

    prior_frames = fit_priors(inputs, plan, encoders, config, batch_size, report, say)
    features: dict[str, list[NDArray[np.float32]]] = {m: [] for m in encoders}
    if encoders and n:
        stage = encode_stage or encode_locally
        features = stage(inputs, plan, encoders, batch_size, progress, report)

    embeddings: dict[str, NDArray[np.float16]] = {}
    for modality, encoder in encoders.items():
        raw = np.concatenate(features[modality]) if features[modality] else np.zeros((0, 0), np.float32)
        t0 = time.perf_counter()
        final = encoder.fit_map(raw) if n else np.zeros((0, encoder.dim), np.float32)
        report.fit_s[modality] = report.fit_s.get(modality, 0.0) + time.perf_counter() - t0
        embeddings[modality] = np.asarray(final, dtype=np.float16)
        report.encode_s.setdefault(modality, 0.0)

    extras = held_out_extras(inputs, plan, encoders, batch_size)
    counts = {"frames_encoded": int(n if encoders else 0), "prior_fit_frames": int(prior_frames)}
    graph = assemble_build(inputs, plan, config, encoders, embeddings, extras, counts)
    report.total_s = time.perf_counter() - start
    return graph, report


def assemble_build(inputs: Sequence[SequenceInput], plan: NodePlan, config: BuildConfig,
                   encoders: Mapping[str, Encoder], embeddings: Mapping[str, NDArray[Any]],
                   extras: Mapping[str, NDArray[Any]], counts: Mapping[str, int]) -> EmbeddingPoseGraph:
    """The map of a node plan whose frames are encoded (`embeddings`, in plan order): its
    sequences' descriptions, statistics (`counts`: frames encoded and fitted on) and graph.
    `build_map` and `epg.mapping.correct` (a rebuild on corrected poses) end here."""
    frames_seen = int(sum(item.sequence.num_frames if item.frames is None else
                          len(range(item.sequence.num_frames)[item.frames]) for item in inputs))
    stats = asdict(plan.stats) | {
        "frames_seen": frames_seen,
        "frames_with_pose": int(sum(plan.frames_per_sequence)),
        **counts,
        "frames_encoded_held_out": len(extras.get(HELD_OUT_BUNDLE, ())),
    }
    sequences = []
    for item, used in zip(inputs, plan.frames_per_sequence):
        desc = item.sequence.describe()
        sequences.append(desc | {"name": item.name or item.sequence.root.name or desc.get("format", ""),
                                 "offset": [float(v) for v in item.offset],
                                 **sequence_span(item), "frames_used": used})
    paths = [inputs[int(s)].sequence.frame(int(i)).frame_id
             for s, i in zip(plan.sequence, plan.frame_index)]
    return assemble_graph(
        config.grid, plan.poses, plan.timestamps, plan.frame_index, plan.sequence, plan.arc_length,
        paths, embeddings, {m: e.describe() for m, e in encoders.items()},
        {m: e.state_dict() for m, e in encoders.items()}, sequences,
        {"config": config.to_dict(), "stats": stats}, config.edge_angle_deg, extras)
