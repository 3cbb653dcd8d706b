"""Re-localization protocols as data: which frames make the map, which are queries, thresholds.

Built-in protocols live in `epg/eval/protocols/*.json` (7-Scenes RedKitchen, the paper's
ScanNet 16 scene pairs and KITTI 6 sequence pairs); a user's own protocol is a JSON file with
the same fields. Scene paths are relative to a data root (`--root`, default $EPG_DATA).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.detect import open_sequence
from epg.data.frame import PosedSequence, PoseTable
from epg.data.options import ReaderOptions
from epg.errors import DatasetError, EpgError
from epg.eval.recall import Thresholds
from epg.geometry.poses import translation
from epg.mapping.builder import world_up
from epg.tasks.relocalize import BundleConfig


def builtin_protocols() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("epg.eval.protocols").iterdir()
                  if p.name.endswith(".json"))


def builtin_protocol_data(name: str) -> dict[str, Any]:
    """The JSON of a built-in protocol, as a dict (a starting point for a custom protocol)."""
    return json.loads(resources.files("epg.eval.protocols").joinpath(f"{name}.json").read_text())


def default_data_root() -> Path:
    return Path(os.environ.get("EPG_DATA", "../shared/data"))


@dataclass
class Protocol:
    name: str
    description: str
    environment: str
    map: list[dict[str, Any]]
    queries: list[dict[str, Any]]
    thresholds: Thresholds
    thin_distance_m: float
    thin_angle_deg: float
    grid: dict[str, float]
    bundle: BundleConfig
    alignment: str = "same-frame"
    source: str = ""
    generate: dict[str, Any] | None = None
    """Settings of `epg.world.generate.generate_world` (rooms, frames, width, height) when the
    protocol runs on generated worlds (`--seeds N` makes N of them)."""
    query_filter: str = "pose"
    """Which queries are kept before thinning: `pose` (default), those with a map node within
    the coarse threshold in distance and, when the thresholds set one, angle, so every query
    has an answer in the map; `position`, distance alone (the paper's rule; the same when the
    thresholds have no angle)."""

    @classmethod
    def load(cls, name_or_path: str | Path) -> Protocol:
        """A built-in protocol by name, or a protocol JSON file."""
        text = str(name_or_path)
        if text in builtin_protocols():
            raw = builtin_protocol_data(text)
            source = f"built-in:{text}"
        else:
            path = Path(text)
            if not path.is_file():
                raise EpgError(f"unknown protocol '{text}' (built-in: {', '.join(builtin_protocols())}; "
                               "or give a protocol .json file)")
            try:
                raw = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise EpgError(f"protocol is not valid JSON ({exc})", path) from None
            source = str(path)
        try:
            t, thin, b = raw["thresholds"], raw["thin"], raw["bundle"]
            return cls(
                name=raw["name"], description=raw.get("description", ""),
                environment=raw.get("environment", "indoor"), map=raw["map"], queries=raw["queries"],
                thresholds=Thresholds(float(t["coarse_m"]), float(t["fine_m"]),
                                      None if t.get("angle_deg") is None else float(t["angle_deg"])),
                thin_distance_m=float(thin["min_distance_m"]), thin_angle_deg=float(thin["min_angle_deg"]),
                grid={k: float(v) for k, v in raw["grid"].items()},
                bundle=BundleConfig(k_b=int(b["k_b"]), k_c=int(b["k_c"]), sigma_xyz=float(b["sigma_xyz"]),
                                    sigma_ang_deg=float(b["sigma_ang_deg"]), stride=int(b.get("stride", 1)),
                                    weighting=b.get("weighting", "rank"), estimate=b.get("estimate", "mean")),
                alignment=raw.get("alignment", "same-frame"), source=source,
                query_filter=_query_filter(raw.get("query_filter", "pose")),
                generate=raw.get("generate"))
        except (KeyError, TypeError, ValueError) as exc:
            raise EpgError(f"protocol '{text}' is missing or has a bad field ({exc})") from None


QUERY_FILTERS = ("pose", "position")


def _query_filter(value: str) -> str:
    if value not in QUERY_FILTERS:
        raise ValueError(f"query_filter must be one of {', '.join(QUERY_FILTERS)}, not '{value}'")
    return value


@dataclass
class Scene:
    """One sequence of a protocol, opened, with its frames in the map's world frame."""

    spec: dict[str, Any]
    sequence: PosedSequence
    table: PoseTable
    """Selected frames; poses already moved into the map world."""
    world: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))

    @property
    def name(self) -> str:
        return str(self.spec.get("scene", self.spec["path"]))

    @property
    def frames(self) -> slice | None:
        f = self.spec.get("frames")
        return None if f is None else slice(int(f[0]), int(f[1]))


def _open(spec: dict[str, Any], root: Path) -> PosedSequence:
    """A protocol sequence: `path` under `root`, optional `format` and reader `options`
    (e.g. `{"image_topic": "/camera/color/image_raw"}` for a bag)."""
    options = ReaderOptions.from_dict(spec.get("options"), spec["path"])
    return open_sequence(root / spec["path"], spec.get("format", "auto"), options)


def _placed(spec: dict[str, Any], seq: PosedSequence, world: NDArray[np.float64]) -> Scene:
    """The scene of `spec` with its selected frames' poses moved into the map world by `world`."""
    scene = Scene(spec, seq, PoseTable(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0, np.int64)), world)
    table = seq.pose_table().select(scene.frames)
    scene.table = PoseTable(world @ table.poses, table.timestamps, table.indices)
    return scene


def open_scenes(protocol: Protocol, root: Path, alignments: dict[str, Any] | None = None,
                ) -> tuple[list[Scene], list[Scene], list[str]]:
    """The protocol's map and query scenes under `root` (missing ones listed in one error),
    and notes about query scenes that cannot be evaluated (no world alignment)."""
    missing = list(dict.fromkeys(s["path"] for s in protocol.map + protocol.queries
                                 if not (root / s["path"]).exists()))
    if missing:
        raise DatasetError(f"protocol '{protocol.name}' needs {len(missing)} dataset folders that "
                           f"are missing under {root}: {', '.join(missing)}")
    alignments = alignments or {}
    maps: list[Scene] = []
    by_name: dict[str, Scene] = {}
    for spec in protocol.map:
        seq = _open(spec, root)
        aligned = _alignment_of(spec, alignments)
        world = aligned if aligned is not None else translation(spec.get("offset", (0, 0, 0)))
        scene = _placed(spec, seq, world)
        maps.append(scene)
        by_name[scene.name] = scene
    queries: list[Scene] = []
    notes: list[str] = []
    for spec in protocol.queries:
        target = by_name.get(spec.get("map_scene", ""), maps[0] if len(maps) == 1 else None)
        name = spec.get("scene", spec["path"])
        aligned = _alignment_of(spec, alignments)
        if spec.get("needs_alignment") and aligned is None:
            notes.append(f"{name}: skipped, needs a world alignment to {spec.get('map_scene')} "
                         "(give it with --alignment FILE)")
            continue
        seq = _open(spec, root)
        if aligned is not None:
            world = aligned
        elif target is None:
            raise EpgError(f"query scene {name} names no map scene")
        elif protocol.alignment == "icp-4-yaw":
            world, note = _icp_alignment(target, seq)
            notes.append(f"{name}: aligned to {target.name} by ICP ({note})")
        else:
            world = target.world
        queries.append(_placed(spec, seq, world))
    return maps, queries, notes


def _icp_alignment(target: Scene, query: PosedSequence) -> tuple[NDArray[np.float64], str]:
    """World transform of a rescan: its scan aligned onto the map scene's (paper Sec. V-A)."""
    from epg.data.fusion import scene_cloud_for
    from epg.tasks.icp import align_scans

    up = np.asarray(world_up([target.sequence.up])[0])
    fixed = scene_cloud_for(target.sequence, voxel=0.05).points
    moving = scene_cloud_for(query, voxel=0.05).points
    result = align_scans(fixed, moving, up)
    return target.world @ result.T, f"fitness {result.fitness:.2f}"


def _alignment_of(spec: dict[str, Any], alignments: dict[str, Any]) -> NDArray[np.float64] | None:
    """The world transform given for a protocol scene, by its scene name or its sequence."""
    for key in (spec.get("scene"), spec.get("sequence")):
        if key is not None and key in alignments:
            return np.asarray(alignments[key], dtype=np.float64)
    return None


def load_alignments(path: Path | None) -> dict[str, Any]:
    """`{scene name or sequence: 4x4 world transform}` from a JSON file (ScanNet/KITTI world
    alignment, e.g. from GPS)."""
    if path is None:
        return {}
    try:
        data = json.loads(Path(path).read_text())
        return {k: np.asarray(v, dtype=float).reshape(4, 4) for k, v in data.items()}
    except (OSError, json.JSONDecodeError, ValueError) as exc:
        raise EpgError(f"cannot read the alignment file ({exc})", path) from None
