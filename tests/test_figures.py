"""The figures README.md and docs/design.md quote are what epg gives today.

Each checked figure is declared once, in `FIGURES` (recomputed from the shared data: pose
passes, protocol query selections, scene clouds, thumbnails; skipped without EPG_DATA) or in
`DEFAULTS` (parameter defaults and constants the pages quote, against the code): the page, the
exact text it appears in (whitespace as Markdown reflows it does not count), the value that
text states, the function that recomputes it and the noise it may drift by. The checks: the
text is still on its page and states that value, and the function still gives it. Only figures
that recompute in a few seconds belong here; a figure that needs encoders, an evaluation or a
timing names its command on the page, with when and on what it was measured, and
`unsourced_timings` fails on a paragraph with a timing figure (ms, s wall, p50/p95/p99, a rate)
that names neither a command nor a date (README and design; the sections in `UNCHECKED_SECTIONS`
are not read yet).

`CITED_NAME` citations (`` `io/images.py: MAX_IMAGE_PIXELS` ``) on both pages must name
something that file defines, and the tool versions design section 18 quotes must be the `dev`
extra's pins.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from types import SimpleNamespace
from typing import cast

import pytest
from conftest import REPO_ROOT, dataset_path

from epg.cli.world_cmd import MAX_FRAMES as MAX_WORLD_FRAMES
from epg.data.detect import detect_format, open_sequence
from epg.data.options import DEFAULT_DEPTH_TOLERANCE_S
from epg.data.views import FRAME_CACHE, SOURCE_CACHE
from epg.encoders.conse import RELEVANCE as CONSE_RELEVANCE
from epg.encoders.vlad import DEFAULT_PCA_DIM
from epg.eval.protocol import Protocol, open_scenes
from epg.eval.redundancy import redundancy_sweep
from epg.eval.reloc import _protocol_grid, select_queries
from epg.eval.seeds import MAX_SEEDS
from epg.geometry.grid import GridConfig
from epg.geometry.points import SCENE_CLOUD_VOXEL_M, SceneCloud
from epg.graph.codec import MAX_TRAIN_POINTS, MIN_CODEC_NODES, OPQ_FIRST_PQ_ITERATIONS
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.views import THUMBNAIL_PX, THUMBNAILS_BY_DEFAULT_UP_TO, thumbnail_jpeg
from epg.io.images import MAX_IMAGE_PIXELS
from epg.mapping.builder import (
    UP_AGREEMENT_DEG,
    BuildConfig,
    NodePlan,
    SequenceInput,
    default_build_config,
    inputs_scene_cloud,
    plan_nodes,
)
from epg.mapping.heldout import HELD_OUT_BUNDLES, HELD_OUT_WIDTH, pick_held_out
from epg.presets import INDOOR, OUTDOOR
from epg.serve.app import BODY_IDLE_TIMEOUT_S
from epg.serve.server import DEFAULT_MAX_CONNECTIONS
from epg.serve.service import THUMBNAIL_CACHE
from epg.serve.settings import ServeSettings
from epg.tasks import verdict
from epg.tasks.disambiguate import disambiguate, group_hits
from epg.tasks.extract import MAX_REPLY_BYTES
from epg.tasks.index import AUTO_EXACT_MAX, DEFAULT_RERANK, SCORE_TOLERANCE
from epg.tasks.profile import BUNDLE_SPACING_S, RelocProfile
from epg.tasks.query import TEXT_CACHE
from epg.tasks.relocalize import SIGMA_ANG_DEG
from epg.viz.scene3d import THUMBNAIL_BUDGET_BYTES
from epg.world.scene import BODY_RADIUS

PAGES = ("README.md", "docs/design.md")
CITED_NAME = re.compile(r"`((?:[\w-]+/)*[\w-]+\.py): ([A-Za-z_]\w*)(?:\.([A-Za-z_]\w*))?")
CODE_FOLDERS = ("src", "tests", "benchmarks")


@dataclass(frozen=True)
class Figure:
    """One figure of a page and how to recompute it."""

    page: str
    text: str
    """Exact text on the page that states the figure (in words around it, so it is found once)."""
    stated: float
    recompute: Callable[[], float]
    tolerance: float = 0.0
    """How far the recomputed value may be from `stated` (the figure's stated noise)."""

    @property
    def label(self) -> str:
        return f"{self.page}: {self.text[:60]}"


def page_text(page: str) -> str:
    return " ".join((REPO_ROOT / page).read_text(encoding="utf-8").split())


@cache
def redkitchen_plan(start: int, stop: int) -> NodePlan:
    """The pose pass `epg build` runs on RedKitchen frames start:stop (no image is decoded)."""
    root = dataset_path("7scenes-redkitchen")
    inputs = [SequenceInput(open_sequence(root, detect_format(root)), frames=slice(start, stop))]
    return plan_nodes(inputs, default_build_config(inputs))


def redkitchen_nodes(start: int, stop: int) -> int:
    """Nodes of `epg build ../shared/data/7scenes-redkitchen --frames start:stop`."""
    return len(redkitchen_plan(start, stop).frame_index)


def redkitchen_held_out(start: int, stop: int) -> int:
    """Held-out frames that build encodes (`epg info --json`: stats.frames_encoded_held_out)."""
    root = dataset_path("7scenes-redkitchen")
    plan = redkitchen_plan(start, stop)
    runs = pick_held_out([(open_sequence(root, detect_format(root)), slice(start, stop), (0.0, 0.0, 0.0))],
                         plan.sequence, plan.frame_index)
    return sum(len(run.frame_index) for run in runs)


@cache
def redkitchen_cloud(voxel: float = SCENE_CLOUD_VOXEL_M) -> SceneCloud:
    """The cloud of `epg build ../shared/data/7scenes-redkitchen --scene-cloud [VOXEL]`."""
    root = dataset_path("7scenes-redkitchen")
    return inputs_scene_cloud([SequenceInput(open_sequence(root, detect_format(root)))], voxel)


def redkitchen_cloud_kpoints(voxel: float = SCENE_CLOUD_VOXEL_M) -> float:
    """Thousands of points of `epg build ../shared/data/7scenes-redkitchen --scene-cloud [VOXEL]`."""
    return len(redkitchen_cloud(voxel).points) / 1000


@cache
def redkitchen_redundancy() -> dict[float, float]:
    """R_50 and R_25 of `epg eval redundancy ../shared/data/7scenes-redkitchen` at (0.4 m, 30, 30)."""
    root = dataset_path("7scenes-redkitchen")
    inputs = [SequenceInput(open_sequence(root, detect_format(root)))]
    return redundancy_sweep(inputs, redkitchen_cloud(), [(0.4, 30.0, 30.0)])[0].r


@cache
def protocol_pose_pass(name: str, query_filter: str) -> tuple[int, int]:
    """(map nodes, queries kept) of `epg eval reloc --protocol NAME --query-filter F`: the
    queries are chosen from the map's node poses alone, so the pose pass gives them."""
    protocol = dataclasses.replace(Protocol.load(name), query_filter=query_filter)
    maps, queries, _ = open_scenes(protocol, dataset_path("7scenes-redkitchen").parent)
    inputs = [SequenceInput(s.sequence, s.name, s.frames, tuple(s.world[:3, 3])) for s in maps]
    plan = plan_nodes(inputs, BuildConfig(grid=_protocol_grid(protocol, maps)))
    nodes = cast(EmbeddingPoseGraph, SimpleNamespace(poses=plan.poses))  # select_queries reads .poses only
    return len(plan.poses), len(select_queries(protocol, queries, nodes, None))


def protocol_queries(name: str, query_filter: str = "pose") -> int:
    return protocol_pose_pass(name, query_filter)[1]


def facing_away(name: str) -> int:
    """Queries the position filter keeps and the pose filter drops (no node faces their way)."""
    return protocol_queries(name, "position") - protocol_queries(name)


def default_of(function: Callable[..., object], parameter: str) -> float:
    """The default value of `function`'s `parameter`."""
    return float(inspect.signature(function).parameters[parameter].default)


def redkitchen_thumbnail_kb() -> float:
    """kB a node of the 128 px thumbnails `epg build ../shared/data/7scenes-redkitchen` prints."""
    root = dataset_path("7scenes-redkitchen")
    sequence = open_sequence(root, detect_format(root))
    frames = redkitchen_plan(0, 1000).frame_index
    stored = sum(len(thumbnail_jpeg(sequence.frame(int(i)).image(), THUMBNAIL_PX)) for i in frames)
    return stored / len(frames) / 1e3


def extract_phrasings() -> int:
    """Phrasings `tests/test_extract.py` covers (its `PHRASINGS` list, read without importing it)."""
    tree = ast.parse((REPO_ROOT / "tests" / "test_extract.py").read_text(encoding="utf-8"))
    lists = [node.value for node in tree.body if isinstance(node, ast.Assign)
             and any(isinstance(t, ast.Name) and t.id == "PHRASINGS" for t in node.targets)]
    return len(lists[0].elts) if lists and isinstance(lists[0], ast.List) else 0


def bundle_stride(rate_hz: float) -> int:
    """`stride` of the profile `epg build` stores for a map recorded at `rate_hz`."""
    return max(1, round(rate_hz * BUNDLE_SPACING_S))


def pyproject_setting(pattern: str) -> list[str]:
    """What `pattern`'s group matches in pyproject.toml (read as text: tomllib needs Python 3.11)."""
    return re.findall(pattern, (REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"), re.MULTILINE)


def bench_default(bench: str, flag: str) -> float:
    """The default of `benchmarks/BENCH.py`'s `--FLAG` (the first number of a list default)."""
    text = (REPO_ROOT / "benchmarks" / f"{bench}.py").read_text(encoding="utf-8")
    found = re.search(rf'add_argument\("--{flag}"[^)]*?default="?([\d_.]+)', text)
    assert found is not None, f"benchmarks/{bench}.py has no --{flag} default"
    return float(found.group(1).replace("_", ""))


def onnx_agreement_tested() -> float:
    """The cosine `tests/test_encoders_onnx.py` requires between the ONNX and torch encoders."""
    text = (REPO_ROOT / "tests" / "test_encoders_onnx.py").read_text(encoding="utf-8")
    return float(re.findall(r"^MIN_COSINE = ([\d.]+)$", text, re.MULTILINE)[0])


def constraints_pins() -> int:
    """`grep -vc '^#' constraints.txt`."""
    lines = (REPO_ROOT / "constraints.txt").read_text(encoding="utf-8").splitlines()
    return sum(1 for line in lines if not line.startswith("#"))


FIGURES = [
    Figure("README.md", "RedKitchen 1000 frames give 36 nodes (3.6 % encoded)", 36,
           lambda: redkitchen_nodes(0, 1000)),
    Figure("README.md", "1000 frames give 36 nodes (3.6 % encoded)", 3.6,
           lambda: round(100 * redkitchen_nodes(0, 1000) / 1000, 1)),
    Figure("README.md", "RedKitchen's 1000 frames give 36 nodes", 36, lambda: redkitchen_nodes(0, 1000)),
    Figure("docs/design.md", "On 7-Scenes RedKitchen 1000 frames give 36 nodes", 36,
           lambda: redkitchen_nodes(0, 1000)),
    Figure("docs/design.md", "1000 frames give 36 nodes (3.6 % encoded).", 3.6,
           lambda: round(100 * redkitchen_nodes(0, 1000) / 1000, 1)),
    Figure("README.md", "36 nodes and 30 held-out frames (6 runs)", 30, lambda: redkitchen_held_out(0, 1000)),
    Figure("docs/design.md", "RedKitchen's 1000 frames: 36 nodes, 30 held-out frames", 30,
           lambda: redkitchen_held_out(0, 1000)),
    Figure("docs/design.md", "frames 0:600: 20 nodes, 15", 15, lambda: redkitchen_held_out(0, 600)),
    Figure("docs/design.md", "frames 0:600: 20 nodes", 20, lambda: redkitchen_nodes(0, 600)),
    Figure("docs/design.md", "frames 0:250: 12 nodes, 10", 10, lambda: redkitchen_held_out(0, 250)),
    Figure("docs/design.md", "RedKitchen 0:300 (12 nodes) keeps 10 held-out frames", 10,
           lambda: redkitchen_held_out(0, 300)),
    Figure("docs/design.md", "RedKitchen 0:300 (12 nodes)", 12, lambda: redkitchen_nodes(0, 300)),
    Figure("README.md", "35 held-out frames live, 30 built", 30, lambda: redkitchen_held_out(0, 1000)),
    Figure("docs/design.md", "(0.4 m, 30 deg, 30 deg) gives 36 nodes", 36, lambda: redkitchen_nodes(0, 1000)),
    Figure("docs/design.md", "on RedKitchen 18.8 k", 18.8, redkitchen_cloud_kpoints, tolerance=0.05),
    Figure("docs/design.md", "18.8 k points, 0.2 MB", 0.2, lambda: redkitchen_cloud().nbytes / 1e6,
           tolerance=0.05),
    Figure("docs/design.md", "against 191.8 k points", 191.8, lambda: redkitchen_cloud_kpoints(0.02),
           tolerance=0.05),
    Figure("docs/design.md", "191.8 k points, 2.3 MB at 0.02 m", 2.3,
           lambda: redkitchen_cloud(0.02).nbytes / 1e6, tolerance=0.05),
    Figure("docs/design.md", "Default voxel 0.05 m", 0.05, lambda: SCENE_CLOUD_VOXEL_M),
    Figure("docs/design.md", "`constraints.txt` (150 packages on", 150, constraints_pins),
    Figure("README.md", "3.7 kB a node at 128 px on RedKitchen", 3.7, redkitchen_thumbnail_kb,
           tolerance=0.05),
    Figure("docs/design.md", "36 nodes, R_50 3.06", 3.06, lambda: redkitchen_redundancy()[50.0],
           tolerance=0.005),
    Figure("docs/design.md", "R_50 3.06, R_25 14.17", 14.17, lambda: redkitchen_redundancy()[25.0],
           tolerance=0.005),
    Figure("README.md", "`7scenes-redkitchen` (paper thinning, 10 queries)", 10,
           lambda: protocol_queries("7scenes-redkitchen")),
    Figure("README.md", "(2 cm / 2 deg thinning, 111 queries)", 111,
           lambda: protocol_queries("7scenes-redkitchen-dense")),
    Figure("docs/design.md", "(11 queries under the position filter", 11,
           lambda: protocol_queries("7scenes-redkitchen", "position")),
    Figure("docs/design.md", "10 under the pose filter", 10, lambda: protocol_queries("7scenes-redkitchen")),
    Figure("docs/design.md", "1 of 11 on 7-Scenes", 1,
           lambda: facing_away("7scenes-redkitchen")),
    Figure("docs/design.md", "33 of 144 on dense", 33,
           lambda: facing_away("7scenes-redkitchen-dense")),
    Figure("docs/design.md", "dense 7-Scenes (144 and 111)", 144,
           lambda: protocol_queries("7scenes-redkitchen-dense", "position")),
    Figure("docs/design.md", "(144 and 111)", 111, lambda: protocol_queries("7scenes-redkitchen-dense")),
    Figure("docs/design.md", "coarse R@1 over 111 queries", 111,
           lambda: protocol_queries("7scenes-redkitchen-dense")),
    Figure("docs/design.md", "`--query-filter position` for the 144", 144,
           lambda: protocol_queries("7scenes-redkitchen-dense", "position")),
    Figure("docs/design.md", "RedKitchen 81.8 (11 queries", 11,
           lambda: protocol_queries("7scenes-redkitchen", "position")),
    Figure("docs/design.md", "the dense set 75.0 (144 queries", 144,
           lambda: protocol_queries("7scenes-redkitchen-dense", "position")),
    Figure("docs/design.md", "effnet-vlad`, 10 queries, 18 nodes", 10,
           lambda: protocol_queries("7scenes-redkitchen")),
    Figure("docs/design.md", "10 queries, 18 nodes from 500 frames", 18,
           lambda: protocol_pose_pass("7scenes-redkitchen", "pose")[0]),
    Figure("docs/design.md", "thinning; 111 queries under the pose filter", 111,
           lambda: protocol_queries("7scenes-redkitchen-dense")),
    Figure("docs/design.md", "144 under the position filter", 144,
           lambda: protocol_queries("7scenes-redkitchen-dense", "position")),
    Figure("docs/design.md", "RedKitchen's 36 nodes give 35", 35,
           lambda: min(DEFAULT_PCA_DIM, redkitchen_nodes(0, 1000) - 1)),
    Figure("README.md", "(a 36-node map keeps at most 35 PCA dimensions)", 35,
           lambda: min(DEFAULT_PCA_DIM, redkitchen_nodes(0, 1000) - 1)),
]
"""Figures recomputed from the data."""

DEFAULTS = [
    Figure("README.md", "the query must beat every phrase by 0.23 in cosine", 0.23,
           lambda: -CONSE_RELEVANCE.margin),
    Figure("README.md", "Gaussian vote kernel: sigma 0.45 m indoors", 0.45, lambda: INDOOR.sigma_xyz),
    Figure("README.md", "sigma 0.45 m indoors, 20 deg", 20, lambda: SIGMA_ANG_DEG),
    Figure("README.md", "indoor dl 0.4 m and vote sigma", 0.4, lambda: INDOOR.dl),
    Figure("README.md", "indoor dl 0.4 m and vote sigma 0.45 m", 0.45, lambda: INDOOR.sigma_xyz),
    Figure("README.md", "outdoor 2.0 m and 2.2 m", 2.0, lambda: OUTDOOR.dl),
    Figure("README.md", "outdoor 2.0 m and 2.2 m", 2.2, lambda: OUTDOOR.sigma_xyz),
    Figure("README.md", "`--depth-tolerance` (0.02 s)", 0.02, lambda: DEFAULT_DEPTH_TOLERANCE_S),
    Figure("docs/design.md", "0.02 s (`DEFAULT_DEPTH_TOLERANCE_S`)", 0.02, lambda: DEFAULT_DEPTH_TOLERANCE_S),
    Figure("README.md", "(`--max-upload-mb`, 20", 20, lambda: ServeSettings.max_upload_mb),
    Figure("README.md", "when it has more than 40 M pixels", 40, lambda: MAX_IMAGE_PIXELS / 1e6),
    Figure("docs/design.md", "**Pixel cap before decoding**: 40 MP", 40, lambda: MAX_IMAGE_PIXELS / 1e6),
    Figure("README.md", "`--header-timeout` (10 s)", 10, lambda: ServeSettings.header_timeout_s),
    Figure("README.md", "`--body-timeout` (60 s", 60, lambda: ServeSettings.body_timeout_s),
    Figure("README.md", "(60 s, no pause over 10 s)", 10, lambda: BODY_IDLE_TIMEOUT_S),
    Figure("README.md", "`--max-client-connections` (64)", 64, lambda: ServeSettings.max_client_connections),
    Figure("README.md", "and at 1024 connections the oldest", 1024, lambda: DEFAULT_MAX_CONNECTIONS),
    Figure("docs/design.md", "**Slow clients**: headers within 10 s", 10,
           lambda: ServeSettings.header_timeout_s),
    Figure("docs/design.md", "a body within 60 s with no pause", 60, lambda: ServeSettings.body_timeout_s),
    Figure("docs/design.md", "with no pause over 10 s, 64", 10, lambda: BODY_IDLE_TIMEOUT_S),
    Figure("docs/design.md", "64 connections per client", 64, lambda: ServeSettings.max_client_connections),
    Figure("docs/design.md", "per client, 1024 in", 1024, lambda: DEFAULT_MAX_CONNECTIONS),
    Figure("docs/design.md", "Thumbnails in an LRU of 1024", 1024, lambda: THUMBNAIL_CACHE),
    Figure("README.md", "`--min-revisit-s` (10 s)", 10, lambda: BuildConfig.min_revisit_s),
    Figure("docs/design.md", "`min_revisit_s` (10 s)", 10, lambda: BuildConfig.min_revisit_s),
    Figure("README.md", "above 50 k nodes a 4-bit PQ", 50, lambda: AUTO_EXACT_MAX / 1000),
    Figure("README.md", "index whose best 100 are re-scored", 100, lambda: DEFAULT_RERANK),
    Figure("docs/design.md", "exact up to 50 k nodes", 50, lambda: AUTO_EXACT_MAX / 1000),
    Figure("docs/design.md", "the best 100 re-scored exactly", 100, lambda: DEFAULT_RERANK),
    Figure("README.md", "lists the 74 phrasings covered", 74, extract_phrasings),
    Figure("README.md", "at most 1 MB is read", 1, lambda: MAX_REPLY_BYTES / 2 ** 20),
    Figure("README.md", "or a cosine beyond 1.02", 1.02, lambda: 1 + SCORE_TOLERANCE),
    Figure("README.md", "maps of up to 10,000 nodes, or `--thumbnails PX`", 10000,
           lambda: THUMBNAILS_BY_DEFAULT_UP_TO),
    Figure("README.md", "3.7 kB a node at 128 px", 128, lambda: THUMBNAIL_PX),
    Figure("README.md", "encodes up to 40 held-out frames", 40, lambda: HELD_OUT_BUNDLES * HELD_OUT_WIDTH),
    Figure("README.md", "in runs of 5, at most", 5, lambda: HELD_OUT_WIDTH),
    Figure("README.md", "at most 8 runs spread over the map", 8, lambda: HELD_OUT_BUNDLES),
    Figure("README.md", "so 8 runs need 41 nodes", 41, lambda: HELD_OUT_BUNDLES * HELD_OUT_WIDTH + 1),
    Figure("README.md", "simple = 0.8 x the 5th", 0.8, lambda: verdict.SIMPLE_MARGIN),
    Figure("README.md", "simple = 0.8 x the 5th", 5, lambda: 100 * verdict.HELD_OUT_QUANTILE),
    Figure("README.md", "bundle = 0.4 x the 5th", 0.4, lambda: verdict.BUNDLE_MARGIN),
    Figure("README.md", "bundle = 0.4 x the 5th", 5, lambda: 100 * verdict.BUNDLE_QUANTILE),
    Figure("README.md", "each raised to reject 95 %", 95, lambda: 100 * verdict.LOOK_ALIKE_QUANTILE),
    Figure("README.md", "threshold (0.85 x the 5th", 0.85, lambda: verdict.APPEARANCE_MARGIN),
    Figure("README.md", "from 0.82 x the appearance", 0.82, lambda: verdict.APPEARANCE_UNDETERMINED_SHARE),
    Figure("README.md", "fewer than 30 nodes, localization", 30, lambda: verdict.MIN_VERDICT_NODES),
    Figure("README.md", "vectors of fewer than 16 dimensions", 16, lambda: verdict.MIN_VERDICT_DIM),
    Figure("README.md", "fewer than 4 held-out runs", 4, lambda: verdict.MIN_HELD_OUT_RUNS),
    Figure("README.md", "1.0` indoors votes with 1.125 m", 1.125, lambda: INDOOR.sigma_for_cell(1.0)),
    Figure("README.md", "stride 10 at 30 Hz", 10, lambda: bundle_stride(30)),
    Figure("README.md", "3 at 10 Hz", 3, lambda: bundle_stride(10)),
    Figure("README.md", "rank-weighted votes, 5 candidates per frame", 5, lambda: RelocProfile.candidates),
    Figure("README.md", "(K_b = 15 frames", 15, lambda: RelocProfile.bundle_frames),
    Figure("README.md", "K_c = 5 candidates each", 5, lambda: RelocProfile.candidates),
    Figure("docs/design.md", "`MAX_TRAIN_POINTS` = 5,000", 5000, lambda: MAX_TRAIN_POINTS),
    Figure("docs/design.md", "first PQ fit runs 10 k-means iterations", 10, lambda: OPQ_FIRST_PQ_ITERATIONS),
    Figure("docs/design.md", "`MapSearch` caches 256 text embeddings", 256, lambda: TEXT_CACHE),
    Figure("docs/design.md", "Defaults `dtheta = dphi = 30 deg`", 30, lambda: GridConfig.dtheta_deg),
    Figure("docs/design.md", "Defaults `dtheta = dphi = 30 deg`", 30, lambda: GridConfig.dphi_deg),
    Figure("docs/design.md", "`SIMPLE_MARGIN` 0.8 x", 0.8, lambda: verdict.SIMPLE_MARGIN),
    Figure("docs/design.md", "`BUNDLE_MARGIN` 0.4 x", 0.4, lambda: verdict.BUNDLE_MARGIN),
    Figure("docs/design.md", "(`LOO_BUNDLE_MARGIN` 0.5)", 0.5, lambda: verdict.LOO_BUNDLE_MARGIN),
    Figure("docs/design.md", "`MIN_VERDICT_NODES` = 30 nodes", 30, lambda: verdict.MIN_VERDICT_NODES),
    Figure("docs/design.md", "`MIN_VERDICT_DIM` = 16 dimensions", 16, lambda: verdict.MIN_VERDICT_DIM),
    Figure("docs/design.md", "`MIN_HELD_OUT_RUNS` = 4 held-out runs", 4, lambda: verdict.MIN_HELD_OUT_RUNS),
    Figure("docs/design.md", "held-out runs or 10 held-out frames", 10, lambda: verdict.MIN_HELD_OUT_FRAMES),
    Figure("docs/design.md", "`SEPARATION_KNOWN_SHARE` = 80 %", 80,
           lambda: 100 * verdict.SEPARATION_KNOWN_SHARE),
    Figure("docs/design.md", "`LOOK_ALIKE_RADIUS_COARSE` = 2 coarse", 2,
           lambda: verdict.LOOK_ALIKE_RADIUS_COARSE),
    Figure("docs/design.md", "coarse thresholds (1.6 m indoors", 1.6,
           lambda: verdict.LOOK_ALIKE_RADIUS_COARSE * INDOOR.coarse_m),
    Figure("docs/design.md", "1.6 m indoors, 30 m", 30,
           lambda: verdict.LOOK_ALIKE_RADIUS_COARSE * OUTDOOR.coarse_m),
    Figure("docs/design.md", "`APPEARANCE_MARGIN` = 0.85", 0.85, lambda: verdict.APPEARANCE_MARGIN),
    Figure("docs/design.md", "(`APPEARANCE_UNDETERMINED_SHARE` = 0.82", 0.82,
           lambda: verdict.APPEARANCE_UNDETERMINED_SHARE),
    Figure("docs/design.md", "`MIN_CODEC_NODES` = 16", 16, lambda: MIN_CODEC_NODES),
    Figure("docs/design.md", "`world generate --frames` at most 100,000", 100000, lambda: MAX_WORLD_FRAMES),
    Figure("docs/design.md", "`eval reloc --seeds` at most 1000", 1000, lambda: MAX_SEEDS),
    Figure("docs/design.md", "Caches: 4 open sources", 4, lambda: SOURCE_CACHE),
    Figure("docs/design.md", "4 open sources, 32 decoded frames", 32, lambda: FRAME_CACHE),
    Figure("docs/design.md", "on by default up to 10,000 nodes at 128 px", 10000,
           lambda: THUMBNAILS_BY_DEFAULT_UP_TO),
    Figure("docs/design.md", "up to 10,000 nodes at 128 px", 128, lambda: THUMBNAIL_PX),
    Figure("README.md", "normal requests beside 300 slow connections", 300,
           lambda: bench_default("bench_slow_clients", "slow")),
    Figure("README.md", "over a ROS bag of 10 k frames", 10,
           lambda: bench_default("bench_bag", "frames") / 1000),
    Figure("README.md", "(10 k / 100 k / 1 M node city maps", 10,
           lambda: bench_default("bench_scale", "sizes") / 1000),
    Figure("docs/design.md", "grew 8 MB over a 1,000-request soak", 1000,
           lambda: bench_default("bench_serve", "soak")),
    Figure("README.md", "the two agree to cosine 0.9999", 0.9999, onnx_agreement_tested),
    Figure("docs/design.md", "`free_space` with `BODY_RADIUS` 0.35 m", 0.35, lambda: BODY_RADIUS),
    Figure("docs/design.md", "(`--image-budget`, 3 MB)", 3, lambda: THUMBNAIL_BUDGET_BYTES / 1e6),
    Figure("docs/design.md", "fails a hung test alone at 900 s", 900,
           lambda: float(pyproject_setting(r"^timeout = (\d+)$")[0])),
    Figure("docs/design.md", "\"texture\" at temperature 10", 10, lambda: CONSE_RELEVANCE.temperature),
    Figure("docs/design.md", "`conse`'s margin is **-0.23**", -0.23, lambda: CONSE_RELEVANCE.margin),
    Figure("docs/design.md", "(`disambiguate(margin=0.7)`)", 0.7, lambda: default_of(disambiguate, "margin")),
    Figure("docs/design.md", "(`group_hits(overlap_threshold=0.1)`", 0.1,
           lambda: default_of(group_hits, "overlap_threshold")),
    Figure("docs/design.md", "(at most `MAX_SEEDS` = 1000", 1000, lambda: MAX_SEEDS),
    Figure("docs/design.md", "must agree within 5 deg (`UP_AGREEMENT_DEG`", 5, lambda: UP_AGREEMENT_DEG),
    Figure("docs/design.md", "60 deg by default", 60, lambda: BuildConfig().edge_angle_deg),
    Figure("docs/design.md", "indoor `dl` 0.4 m", 0.4, lambda: INDOOR.dl),
    Figure("docs/design.md", "indoor `dl` 0.4 m, vote sigma 0.45 m", 0.45, lambda: INDOOR.sigma_xyz),
    Figure("docs/design.md", "thresholds 0.8 / 0.3 m", 0.8, lambda: INDOOR.coarse_m),
    Figure("docs/design.md", "thresholds 0.8 / 0.3 m", 0.3, lambda: INDOOR.fine_m),
    Figure("docs/design.md", "query thinning 0.3 m / 20 deg", 0.3, lambda: INDOOR.thin_distance_m),
    Figure("docs/design.md", "query thinning 0.3 m / 20 deg", 20, lambda: INDOOR.thin_angle_deg),
    Figure("docs/design.md", "outdoor 2.0 m, 2.2 m", 2.2, lambda: OUTDOOR.sigma_xyz),
    Figure("docs/design.md", "outdoor 2.0 m, 2.2 m, 15 / 3 m", 15, lambda: OUTDOOR.coarse_m),
    Figure("docs/design.md", "2.2 m, 15 / 3 m, 3 m", 3, lambda: OUTDOOR.fine_m),
    Figure("docs/design.md", "15 / 3 m, 3 m / 10 deg", 3, lambda: OUTDOOR.thin_distance_m),
    Figure("docs/design.md", "15 / 3 m, 3 m / 10 deg", 10, lambda: OUTDOOR.thin_angle_deg),
]
"""Parameter defaults the pages quote, against the code's constants (no data needed)."""


def stated_in(figure: Figure) -> bool:
    """Whether the figure's text states its value (as a whole number where it is one, with or
    without thousands commas)."""
    values = {f"{figure.stated:g}"}
    if figure.stated == int(figure.stated):
        values.add(f"{figure.stated:,.0f}")
    return any(re.search(rf"(?<![\d.,]){re.escape(value)}(?![\d])", figure.text) for value in values)


def drift(figure: Figure) -> str | None:
    """Why the page and the code disagree on `figure`, or None."""
    if figure.text not in page_text(figure.page):
        return f"{figure.page} no longer says {figure.text!r}"
    if not stated_in(figure):
        return f"{figure.text!r} does not state {figure.stated:g}"
    value = figure.recompute()
    if abs(value - figure.stated) > figure.tolerance:
        return f"{figure.page} says {figure.stated:g} ({figure.text!r}); it is {value:g} now"
    return None


def defines(path: Path, name: str, member: str | None) -> bool:
    text = path.read_text(encoding="utf-8")
    top = re.search(rf"^(?:\s*(?:async def|def|class) {name}\b|{name}\s*[:=])", text, re.MULTILINE)
    if top is None or member is None:
        return top is not None
    return re.search(rf"^\s+(?:def {member}\b|{member}\s*[:=])", text[top.start():], re.MULTILINE) is not None


def broken_names(pages: tuple[str, ...] = PAGES) -> list[str]:
    """`page: file.py: NAME` for each citation whose file does not define NAME (or holds no such file)."""
    files = [p for folder in CODE_FOLDERS for p in (REPO_ROOT / folder).rglob("*.py")]
    broken = []
    for page in pages:
        for cited, name, member in sorted(set(CITED_NAME.findall(page_text(page)))):
            candidates = [p for p in files if p.as_posix().endswith("/" + cited)]
            if not any(defines(p, name, member or None) for p in candidates):
                broken.append(f"{page}: {cited}: {name}{'.' + member if member else ''}")
    return broken


TIMING = re.compile(r"\d\s?(?:ms|µs|s wall)\b|\bp(?:50|95|99)\b"
                    r"|\d\s?(?:[Mk] )?(?:poses|frames|images|queries|requests|req)/s\b")
"""A timing figure: milliseconds, seconds of wall time, a percentile, a rate."""
PROVENANCE = re.compile(r"`[^`]*(?:\bepg |bench_\w+\.py|benchmarks/|python |pytest|\.ci/)[^`]*`"
                        r"|measured on|command not recorded|\b20\d\d-\d\d-\d\d\b")
"""What names where a figure came from: a command, a benchmark, or when it was measured."""
UNCHECKED_SECTIONS = ("## 29.",)
"""Sections whose figures this check does not read yet (their own work states them)."""
NO_PROVENANCE_NEEDED: tuple[str, ...] = ("- **Pairing** (`ros2/pairing.py`)",)
"""Start of a paragraph whose timing figures are not measurements (the pairing's settings)."""


def covered_text(page: str) -> str:
    """The page without its `UNCHECKED_SECTIONS` (a section runs to the next `## ` heading)."""
    text = (REPO_ROOT / page).read_text(encoding="utf-8")
    return "".join(s for s in re.split(r"(?m)^(?=## )", text) if not s.startswith(UNCHECKED_SECTIONS))


def paragraphs(text: str) -> list[str]:
    """Paragraphs and list items, each on one line; a table joined to the paragraph before it
    (the text that introduces a table names its command)."""
    blocks: list[list[str]] = []
    current: list[str] = []
    for line in [*text.splitlines(), ""]:
        if (not line.strip() or re.match(r"\s*(?:[-*]|\d+\.) ", line)) and current:
            blocks.append(current)
            current = []
        if line.strip():
            current.append(line)
    joined: list[str] = []
    for block in blocks:
        paragraph = " ".join(" ".join(block).split())
        if paragraph.startswith("|") and joined:
            joined[-1] += " " + paragraph
        else:
            joined.append(paragraph)
    return joined


def unsourced_timings(page: str, text: str | None = None) -> list[str]:
    """`page: paragraph start` for each paragraph with a timing figure and no `PROVENANCE`."""
    found = []
    for paragraph in paragraphs(covered_text(page) if text is None else text):
        if TIMING.search(paragraph) and not PROVENANCE.search(paragraph) \
                and not paragraph.startswith(NO_PROVENANCE_NEEDED):
            found.append(f"{page}: {paragraph[:100]}")
    return found


class TestFigures:
    @pytest.mark.parametrize("figure", FIGURES + DEFAULTS, ids=lambda f: f.label)
    def test_the_page_states_it_and_the_code_gives_it(self, figure: Figure) -> None:
        assert drift(figure) is None, drift(figure)

    def test_a_drifted_or_reworded_figure_is_caught(self) -> None:
        pins = "`constraints.txt` (150 packages on"
        assert drift(Figure("docs/design.md", pins, 150, lambda: 151)) == (
            f"docs/design.md says 150 ({pins!r}); it is 151 now")
        assert "does not state 149" in str(drift(Figure("docs/design.md", pins, 149, lambda: 149)))
        assert "no longer says" in str(drift(Figure("README.md", "a figure nobody wrote 7", 7, lambda: 7)))
        assert drift(Figure("docs/design.md", pins, 150, lambda: 152, tolerance=2)) is None


QUOTED_TOOL_PINS = ("ruff", "mypy", "pytest", "pytest-timeout", "hypothesis", "httpx")


def quoted_tool_pins() -> list[str]:
    """`NAME VERSION` of each `QUOTED_TOOL_PINS` tool that design section 18 quotes."""
    text = page_text("docs/design.md")
    return [m.group(0) for name in QUOTED_TOOL_PINS
            for m in re.finditer(rf"(?<![\w-]){re.escape(name)} \d[\d.]*\d", text)]


class TestToolPins:
    def test_the_quoted_pins_are_the_dev_extra(self) -> None:
        pins = set(pyproject_setting(r'"([\w-]+==[\d.]+)"'))
        quoted = quoted_tool_pins()
        assert len(quoted) == len(QUOTED_TOOL_PINS), quoted
        assert [q for q in quoted if q.replace(" ", "==") not in pins] == []


class TestCitedNames:
    def test_every_cited_name_is_defined_where_cited(self) -> None:
        assert broken_names() == []

    def test_the_checker_sees_a_wrong_name(self, tmp_path: Path) -> None:
        page = tmp_path / "page.md"
        page.write_text("capped (`serve/service.py: MAX_PIXELS`), (`io/images.py: MAX_IMAGE_PIXELS`), "
                        "(`service.py: ServedMap.lock`), (`service.py: ServedMap.nothing`)")
        assert broken_names((str(page),)) == [f"{page}: serve/service.py: MAX_PIXELS",
                                              f"{page}: service.py: ServedMap.nothing"]


class TestProvenance:
    @pytest.mark.parametrize("page", PAGES)
    def test_every_timing_names_its_command_or_date(self, page: str) -> None:
        assert unsourced_timings(page) == []

    def test_a_timing_without_provenance_is_caught(self) -> None:
        text = ("## 3. Fast\n\nA query takes 4 ms.\n\n"
                "- **Warm**: p50 6 ms\n  (`benchmarks/bench_serve.py`).\n"
                "- Cold: 2.1 s wall, measured on 2026-12-25.\n\nThe table (`epg eval reloc`):\n\n"
                "| a | b |\n|---|---|\n| 3 ms | 4 ms |\n\nAnother table:\n\n| c |\n|---|\n| 5 ms |\n")
        assert unsourced_timings("page.md", text) == ["page.md: A query takes 4 ms.",
                                                      "page.md: Another table: | c | |---| | 5 ms |"]

    def test_unchecked_sections_are_left_out(self) -> None:
        assert "## 29." not in covered_text("docs/design.md")
        assert "## 28." in covered_text("docs/design.md")
