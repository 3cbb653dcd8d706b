"""`epg build` as one library call: datasets on disk in, a saved map out.

hloc-style step: `main()` does what the command does (open and describe the datasets, pick the
up vector, create the encoders, build, optionally store a scene cloud, write atomically); the
CLI only parses flags and prints. A Python user calling it gets the same bytes as the command.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from numpy.typing import ArrayLike

from epg.data.detect import detect_format, open_sequence
from epg.data.options import ReaderOptions
from epg.encoders.base import Encoder, encoder_class
from epg.encoders.choice import DOWNLOADABLE, EncoderChoice, choose_encoders
from epg.errors import EpgError
from epg.graph.codec import CodecSpec
from epg.graph.compress import compress_graph
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import attach_scene_cloud
from epg.graph.storage import is_map_file, save_map
from epg.io.atomic import check_output
from epg.mapping.builder import (
    BuildConfig,
    BuildReport,
    SequenceInput,
    build_map,
    default_build_config,
    inputs_environment,
    inputs_scene_cloud,
    inputs_up,
)
from epg.presets import environment as preset

DEFAULT_SEMANTIC: str | None = None
DEFAULT_LOCALIZATION: str | None = None
"""None: the best encoder this machine has (`epg.encoders.choice`); 'none': no encoder."""


@dataclass
class OpenedDataset:
    """A dataset of a build: where it is, the format it was read as, and how that was decided."""

    path: Path
    format: str
    detected: bool
    input: SequenceInput


@dataclass
class BuildResult:
    graph: EmbeddingPoseGraph
    report: BuildReport
    datasets: list[OpenedDataset]
    up_source: str
    encoders: dict[str, Encoder]
    notes: list[str] = field(default_factory=list)
    choices: list[EncoderChoice] = field(default_factory=list)
    """Which encoder each modality got and why (named, or the default and its reason)."""
    environment_source: str = ""


def open_datasets(paths: Sequence[str | Path], format: str = "auto", frames: slice | None = None,
                  offsets: Sequence[tuple[float, float, float]] | None = None,
                  reader_options: ReaderOptions | None = None,
                  scale: float | None = None) -> list[OpenedDataset]:
    """Open each dataset (its format detected unless given) as an input of one map;
    `reader_options` say what to take from ROS bags (topics, frames); `scale` (metres per pose
    unit) is for layouts whose poses are not metric (NeRF)."""
    if offsets and len(offsets) != len(paths):
        raise EpgError(f"{len(offsets)} offsets for {len(paths)} datasets")
    opened = []
    for n, raw in enumerate(paths):
        path = Path(raw)
        fmt = detect_format(path) if format == "auto" else format
        sequence = open_sequence(path, fmt, reader_options,
                                 **({"scale": scale} if scale is not None else {}))
        offset = tuple(float(v) for v in offsets[n]) if offsets else (0.0, 0.0, 0.0)
        opened.append(OpenedDataset(path, fmt, format == "auto",
                                    SequenceInput(sequence, name=path.name, frames=frames,
                                                  offset=offset)))  # type: ignore[arg-type]
    return opened


def create_map_encoders(semantic: str | None = DEFAULT_SEMANTIC,
                        localization: str | None = DEFAULT_LOCALIZATION, vocab: str | Path | None = None,
                        device: str | None = None, allow_download: bool = False,
                        progress: bool = True) -> tuple[dict[str, Encoder], list[EncoderChoice]]:
    """The encoders of a map by registry name ('none' for no encoder of a modality, None for
    the default of `epg.encoders.choice`) and why each was chosen, with a fitted vocabulary
    from `epg fit-vocab` loaded into the localization encoder. With `allow_download`, missing
    weights of a named paper encoder are fetched first (nothing is downloaded otherwise)."""
    if allow_download:
        from epg.encoders.weights import download_weights

        for name in (semantic, localization):
            if name in DOWNLOADABLE and not encoder_class(name).weights_available():
                download_weights(name, progress=progress)
    runtime = {"device": device} if device is not None else {}
    encoders, choices = choose_encoders(semantic, localization, **runtime)
    if vocab is not None:
        loc = encoders.get("localization")
        if loc is None or not hasattr(loc, "load_vocabulary"):
            raise EpgError("a vocabulary needs a VLAD localization encoder", vocab)
        loc.load_vocabulary(vocab)
    return encoders, choices


def main(datasets: Sequence[str | Path], output: str | Path, semantic: str | None = DEFAULT_SEMANTIC,
         localization: str | None = DEFAULT_LOCALIZATION, format: str = "auto",
         frames: slice | None = None, offsets: Sequence[tuple[float, float, float]] | None = None,
         up: ArrayLike | None = None, scene_cloud: float | None = None, vocab: str | Path | None = None,
         device: str | None = None, batch_size: int = 16, progress: bool = True,
         log: Callable[[str], None] | None = None, info: Callable[[str], None] | None = None,
         reader_options: ReaderOptions | None = None, scale: float | None = None,
         codec: str | CodecSpec | None = None,
         keep_fp16: bool = False, ray: str | None = None, ray_workers: int | None = None,
         environment: str | None = None, allow_download: bool = False,
         before_save: Callable[[EmbeddingPoseGraph], None] | None = None,
         **settings: Any) -> BuildResult:
    """Build and save the map of `datasets` exactly as `epg build` does.

    `settings` are BuildConfig fields or grid cell sizes (`dl`, `dtheta_deg`, `dphi_deg`; None:
    the environment's); `environment` overrides what the datasets declare; `scene_cloud` is
    the voxel (metres) of a scene cloud stored with the map, None for none.
    `codec` (e.g. `opq64`): store the embeddings as product-quantised codes (`keep_fp16`:
    beside the fp16 vectors), see `epg.graph.codec`. `ray`: encode the node frames on a Ray
    cluster at this address (`""` Ray's default, `auto`, `local`, `ray://...`) with
    `ray_workers` encoder actors (default one per GPU, else per CPU), see
    `epg.mapping.distributed`; Ray started here is shut down at the end.
    `info` receives what was decided before the work starts (formats, environment, grid,
    encoders and why, a warning when poses are not metric and no `scale` says how to make them
    so), `log` the progress messages of the build. `before_save` runs on the built map before
    it is written (`epg build` stores the map's known/unknown thresholds there).
    """
    say = log or (lambda _m: None)
    tell = info or (lambda _m: None)
    check_output(output, [*datasets, *([vocab] if vocab else [])], what="map", replaceable=is_map_file)
    opened = open_datasets(datasets, format, frames, offsets, reader_options, scale)
    inputs = [d.input for d in opened]
    _, up_source = inputs_up(inputs, up)
    _, env_source = inputs_environment(inputs, environment)
    try:
        config: BuildConfig = default_build_config(inputs, up, environment, **settings)
    except ValueError as exc:
        raise EpgError(str(exc)) from None
    spec = CodecSpec.parse(codec) if isinstance(codec, str) else codec
    encoders, choices = create_map_encoders(semantic, localization, vocab, device, allow_download,
                                            progress)
    for d in opened:
        seq = d.input.sequence
        skipped = f", {len(seq.skipped)} unusable poses skipped" if seq.skipped else ""
        tell(f"dataset {d.path}: format {d.format} ({'detected' if d.detected else 'given'}), "
             f"{seq.num_frames} frames{skipped}, {seq.environment}")
        for note in seq.notes:
            tell(f"  {note}")
    grid, env = config.grid, preset(config.environment)
    for d in opened:
        if d.input.sequence.describe().get("metric") is False:
            tell(f"warning: {d.path}: {d.format} poses are in the scene's own units, not metres, "
                 f"yet the {grid.dl} m cell applies to them as if they were; pass --scale "
                 "METRES_PER_UNIT (e.g. a known distance in metres / the same distance in the poses)")
    tell(f"environment: {env.name} ({env_source}): dl {grid.dl} m"
         f"{' (given)' if settings.get('dl') is not None else ''}, "
         f"bundle vote sigma {env.sigma_for_cell(grid.dl)} m")
    tell(f"grid: dl {grid.dl} m, dtheta {grid.dtheta_deg} deg, dphi {grid.dphi_deg} deg, "
         f"up {tuple(round(v, 4) for v in grid.up)} ({up_source})")
    reasons = {c.modality: c.reason for c in choices}
    for modality in ("semantic", "localization"):
        enc = encoders.get(modality)
        tell(f"{modality} encoder: " + (f"{enc.name} ({reasons[modality]}; weights: "
                                        f"{enc.weights_source()})" if enc else
                                        f"none ({reasons.get(modality, 'named')})"))
    stage, started_ray = None, False
    if ray is not None:
        from epg.mapping import distributed

        started_ray = distributed.connect(ray or None)
        stage = distributed.ray_encode_stage(ray_workers, device)
    try:
        graph, report = build_map(inputs, encoders, config, batch_size=batch_size, progress=progress,
                                  log=log, encode_stage=stage)
    finally:
        if started_ray:
            distributed.shutdown()
    if scene_cloud is not None:
        cloud = inputs_scene_cloud(inputs, scene_cloud)
        attach_scene_cloud(graph, cloud)
        say(f"scene cloud: {len(cloud.points)} points, {cloud.nbytes / 1e6:.2f} MB")
    if spec is not None:
        graph = compress_graph(graph, spec, keep_fp16=keep_fp16, log=say)
    if before_save is not None:
        before_save(graph)
    save_map(graph, output)
    return BuildResult(graph, report, opened, up_source, encoders, choices=choices,
                       environment_source=env_source)
