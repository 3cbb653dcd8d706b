"""`epg build` as one library call: datasets on disk in, a saved map out.

hloc-style step: `main()` does what the command does (open and describe the datasets, pick the
up vector, create the encoders, build, optionally store a scene cloud, write atomically); the
CLI only parses flags and prints. A Python user calling it gets the same bytes as the command.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.detect import detect_format, open_sequence
from epg.data.options import ReaderOptions
from epg.encoders.base import Encoder, encoder_class
from epg.encoders.choice import DOWNLOADABLE, EncoderChoice, choose_encoders
from epg.errors import EpgError
from epg.flags import settings_record
from epg.graph.codec import CodecSpec
from epg.graph.compress import compress_graph
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.scene import attach_scene_cloud
from epg.graph.storage import is_map_file, save_map
from epg.graph.views import attach_thumbnails, default_thumbnails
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
from epg.mapping.settings import DEFAULT_LOCALIZATION as DEFAULT_LOCALIZATION
from epg.mapping.settings import DEFAULT_SEMANTIC as DEFAULT_SEMANTIC
from epg.mapping.settings import SETTINGS_KEY as SETTINGS_KEY
from epg.mapping.settings import BuildSettings as BuildSettings
from epg.presets import environment as preset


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


def build_settings(settings: BuildSettings | None = None, **overrides: Any) -> BuildSettings:
    """`settings` (default: every default) with `overrides` (BuildSettings fields) applied."""
    unknown = sorted(set(overrides) - {f.name for f in fields(BuildSettings)})
    if unknown:
        raise TypeError(f"unknown build settings: {', '.join(unknown)}")
    return replace(settings or BuildSettings(), **overrides)


def main(datasets: Sequence[str | Path], output: str | Path, settings: BuildSettings | None = None, *,
         progress: bool = True, log: Callable[[str], None] | None = None,
         info: Callable[[str], None] | None = None,
         before_save: Callable[[EmbeddingPoseGraph], None] | None = None,
         **overrides: Any) -> BuildResult:
    """Build and save the map of `datasets` exactly as `epg build` does.

    `settings` (`BuildSettings`; `overrides` replace single fields, e.g. `frames=slice(0, 500)`)
    say what to build. `info` receives what was decided before the work starts (formats,
    environment, grid, encoders and why, a warning when poses are not metric and no `scale`
    says how to make them so), `log` the progress messages of the build. `before_save` runs on
    the built map before it is written (`epg build` stores the map's known/unknown thresholds
    there). The readers are closed at the end (no bag stays open)."""
    s = build_settings(settings, **overrides)
    say = log or (lambda _m: None)
    tell = info or (lambda _m: None)
    check_output(output, [*datasets, *([s.vocab] if s.vocab else [])], what="map", replaceable=is_map_file)
    opened = open_datasets(datasets, s.format, s.frames, s.offsets, s.reader_options, s.scale)
    inputs = [d.input for d in opened]
    try:
        try:
            config: BuildConfig = default_build_config(inputs, s.up, s.environment, **s.config_fields())
        except ValueError as exc:
            raise EpgError(str(exc)) from None
        spec = CodecSpec.parse(s.codec) if isinstance(s.codec, str) else s.codec
        encoders, choices = create_map_encoders(s.semantic, s.localization, s.vocab, s.device,
                                                s.allow_download, progress)
        up_source, env_source = describe_build(opened, config, s, encoders, choices, tell)
        graph, report = encode_map(inputs, encoders, config, s, progress, log)
        if s.scene_cloud is not None:
            cloud = inputs_scene_cloud(inputs, s.scene_cloud)
            attach_scene_cloud(graph, cloud)
            say(f"scene cloud: {len(cloud.points)} points, {cloud.nbytes / 1e6:.2f} MB")
        if spec is not None:
            graph = compress_graph(graph, spec, keep_fp16=s.keep_fp16, log=say)
        store_thumbnails(graph, inputs, s.thumbnails, say)
        graph.build[SETTINGS_KEY] = settings_record(s)
        if before_save is not None:
            before_save(graph)
        save_map(graph, output)
        return BuildResult(graph, report, opened, up_source, encoders, choices=choices,
                           environment_source=env_source)
    finally:
        for d in opened:
            d.input.sequence.close()


def store_thumbnails(graph: EmbeddingPoseGraph, inputs: Sequence[SequenceInput], px: int | None,
                     say: Callable[[str], None]) -> None:
    """Store the nodes' thumbnails (`px`: longest side; None: `default_thumbnails`), read
    through the build's open readers (no lookup by frame id)."""
    size = default_thumbnails(len(graph)) if px is None else px
    if size:
        stored = attach_thumbnails(graph, size, image_of=partial(node_frame_image, inputs, graph))
        say(f"thumbnails: {size} px, {stored / 1e6:.2f} MB ({stored / max(len(graph), 1) / 1e3:.1f} kB "
            "a node)")


def node_frame_image(inputs: Sequence[SequenceInput], graph: EmbeddingPoseGraph,
                     node: int) -> NDArray[np.uint8]:
    """Node `node`'s frame, from the reader that built it."""
    sequence = inputs[int(graph.sequence[node])].sequence
    return sequence.frame(int(graph.frame_index[node])).image()


def describe_build(opened: Sequence[OpenedDataset], config: BuildConfig, s: BuildSettings,
                   encoders: dict[str, Encoder], choices: Sequence[EncoderChoice],
                   tell: Callable[[str], None]) -> tuple[str, str]:
    """Tell what the build decided before it works (datasets, units, environment, grid,
    encoders and why); returns where the up vector and the environment came from."""
    inputs = [d.input for d in opened]
    _, up_source = inputs_up(inputs, s.up)
    _, env_source = inputs_environment(inputs, s.environment)
    for d in opened:
        seq = d.input.sequence
        skipped = f", {len(seq.skipped)} unusable poses skipped" if seq.skipped else ""
        tell(f"dataset {d.path}: format {d.format} ({'detected' if d.detected else 'given'}), "
             f"{seq.num_frames} frames{skipped}, {seq.environment}")
        intr = seq.intrinsics
        tell(f"  camera: fx {intr.fx:.2f} fy {intr.fy:.2f} cx {intr.cx:.2f} cy {intr.cy:.2f} "
             f"{intr.width}x{intr.height} from {seq.camera_origin}; distortion: "
             f"{seq.camera_distortion}")
        for note in seq.notes:
            tell(f"  {note}")
    grid, env = config.grid, preset(config.environment)
    for d in opened:
        if d.input.sequence.describe().get("metric") is False:
            tell(f"warning: {d.path}: {d.format} poses are in the scene's own units, not metres, "
                 f"yet the {grid.dl} m cell applies to them as if they were; pass --scale "
                 "METRES_PER_UNIT (e.g. a known distance in metres / the same distance in the poses)")
    tell(f"environment: {env.name} ({env_source}): dl {grid.dl} m"
         f"{' (given)' if s.dl is not None else ''}, "
         f"bundle vote sigma {env.sigma_for_cell(grid.dl)} m")
    tell(f"grid: dl {grid.dl} m, dtheta {grid.dtheta_deg} deg, dphi {grid.dphi_deg} deg, "
         f"up {tuple(round(v, 4) for v in grid.up)} ({up_source})")
    reasons = {c.modality: c.reason for c in choices}
    for modality in ("semantic", "localization"):
        enc = encoders.get(modality)
        tell(f"{modality} encoder: " + (f"{enc.name} ({reasons[modality]}; weights: "
                                        f"{enc.weights_source()})" if enc else
                                        f"none ({reasons.get(modality, 'named')})"))
    return up_source, env_source


def encode_map(inputs: Sequence[SequenceInput], encoders: dict[str, Encoder], config: BuildConfig,
               s: BuildSettings, progress: bool, log: Callable[[str], None] | None
               ) -> tuple[EmbeddingPoseGraph, BuildReport]:
    """Sample and encode the map here, or with the encoding stage on Ray (`s.ray`)."""
    stage, started_ray = None, False
    if s.ray is not None:
        from epg.mapping import distributed

        started_ray = distributed.connect(s.ray or None)
        stage = distributed.ray_encode_stage(s.ray_workers, s.device)
    try:
        return build_map(inputs, encoders, config, batch_size=s.batch_size, progress=progress,
                         log=log, encode_stage=stage)
    finally:
        if started_ray:
            distributed.shutdown()
