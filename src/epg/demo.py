"""`epg demo`: every capability on a generated world, no data and no network needed.

1. generate (or reuse) a small multi-room world with two walks (`epg world generate`);
2. build a map of walk 1 with the offline encoders (conse + effnet-vlad) and a scene cloud;
3. a text query, a disambiguation case (the cat photo hangs in two rooms), an image query
   with a walk-2 frame, a navigation request, and bundle / ICP-bundle re-localization of
   walk-2 frames;
4. `report.html` with the answers and their images, a top-down plot with the path, the 3-D
   view and the timings. The world's labels say whether each answer is right.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from epg import __version__
from epg.data.folder import FolderSequence
from epg.data.fusion import scene_cloud_for
from epg.encoders.base import create_encoder
from epg.errors import EpgError
from epg.geometry.points import SceneCloud
from epg.geometry.poses import pose_errors
from epg.graph.scene import attach_scene_cloud
from epg.graph.storage import save_map
from epg.io.atomic import write_text_atomic
from epg.io.images import read_image_file
from epg.mapping.builder import BuildReport, SequenceInput, build_map
from epg.tasks.disambiguate import Disambiguation, disambiguate
from epg.tasks.extract import extract_query
from epg.tasks.icp import FrameClouds, IcpRefiner
from epg.tasks.navigate import Navigation, navigate_to
from epg.tasks.profile import map_profile
from epg.tasks.query import MapSearch, QueryHit
from epg.tasks.relocalize import bundle_relocalize
from epg.tasks.verdict import assess
from epg.viz.report import Report, file_data_uri, image_data_uri
from epg.viz.topdown import plot_topdown

WORLD = {"seed": 10, "rooms": 3, "frames": 900, "width": 320, "height": 240}
"""Seed 10 hangs the cat photo in rooms 0 and 2 and the coffee photo in room 1."""
TEXT_QUERY = ("a sofa", "sofa")
ASK = ("Where is the cat?", "picture:cat")
"""Then the user picks the first place and the robot navigates there."""
RELOC_FRAMES = (0.1, 0.25, 0.4, 0.55, 0.7, 0.85)
"""Where along walk 2 the re-localized frames are (fractions of the walk)."""


@dataclass
class DemoResult:
    out_dir: Path
    report: Path
    timings: dict[str, float] = field(default_factory=dict)
    facts: dict[str, Any] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    """CPU seconds (user + system, the world's rendering child included) of each step."""


def _cpu_seconds() -> float:
    """CPU time of this process and of its finished children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@contextmanager
def _timed(timings: dict[str, float], cpu: dict[str, float], name: str,
           say: Callable[[str], None]) -> Iterator[None]:
    say(f"[demo] {name} ...")
    t0, c0 = time.perf_counter(), _cpu_seconds()
    yield
    timings[name], cpu[name] = time.perf_counter() - t0, _cpu_seconds() - c0
    say(f"[demo] {name}: {timings[name]:.1f} s ({cpu[name]:.1f} s CPU)")


def _world(out: Path, say: Callable[[str], None]) -> Path:
    """The demo world under `out/world`, generated once and reused while its settings match."""
    from epg.world.generate import generate_world

    world = out / "world"
    meta = world / "world.json"
    if meta.is_file():
        info = json.loads(meta.read_text())
        if all(info.get(k) == v for k, v in WORLD.items()):
            say(f"[demo] reusing the world in {world}")
            return world
    generate_world(world, overwrite=True, **WORLD)  # type: ignore[arg-type]
    return world


class Labels:
    """What a frame of the world really shows, from its per-pixel label image."""

    def __init__(self, world: Path) -> None:
        data = json.loads((world / "labels.json").read_text())
        self.ids = {name: int(i) for i, name in data["labels"].items()}

    def share(self, walk: Path, frame_path: str, label: str) -> float:
        """Fraction of the frame's pixels that show `label`."""
        name = Path(frame_path).with_suffix(".png").name
        try:
            image = read_image_file(walk / "labels" / name, cv2.IMREAD_UNCHANGED)
        except EpgError:
            return 0.0
        return float(np.mean(image == self.ids[label]))


def _thumb(search: MapSearch, hit: QueryHit) -> str:
    return image_data_uri(search.views.image(hit.node), 320)


@dataclass
class _DemoRun:
    """What the demo's steps share: where it writes, the world, the map and what was found."""

    out: Path
    say: Callable[[str], None]
    world: Path
    labels: Labels
    report: Report
    timings: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)
    facts: dict[str, Any] = field(default_factory=dict)

    @property
    def walk1(self) -> Path:
        return self.world / "walk1"

    def timed(self, name: str) -> AbstractContextManager[None]:
        return _timed(self.timings, self.cpu, name, self.say)


def run_demo(out_dir: str | Path = "epg-demo", progress: bool = True,
             log: Callable[[str], None] | None = None) -> DemoResult:
    """Run the whole demo into `out_dir` and return where the report is: the map, a text query,
    "which one?", an image query, navigation, re-localization and the 3-D view, one report
    section each."""
    say = log or (lambda m: print(m, file=sys.stderr))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}
    with _timed(timings, cpu, "world", say):
        world = _world(out, say)
    title = f"epg {__version__} demo: an Embedding Pose Graph of a generated world"
    run = _DemoRun(out, say, world, Labels(world), Report(title), timings, cpu)
    query_seq = FolderSequence(world / "walk2")
    search, cloud, build = _map_section(run, progress)
    _text_section(run, search)
    answer, question = _ask_section(run, search)
    _image_section(run, search, query_seq)
    nav = _navigation_section(run, search, query_seq, answer, question)
    _relocalization_section(run, search, query_seq, cloud.points)
    with run.timed("3-D view"):
        view = _view(search, out / "view.html", cloud.points, nav)
    run.report.heading("7. The map in 3-D")
    run.report.iframe(view.name, "node frustums coloured by the cat query, the route, the scene cloud "
                      "and the grid's angular partition (drag to orbit; opens offline)")
    path = _timings_section(run, build)
    write_text_atomic(out / "demo.json", json.dumps({"timings": timings, "cpu_s": cpu, "facts": run.facts},
                                                    indent=2))
    return DemoResult(out, path, timings, run.facts, cpu)


def _map_section(run: _DemoRun, progress: bool) -> tuple[MapSearch, SceneCloud, BuildReport]:
    """Build walk 1's map with a scene cloud and describe it."""
    map_seq = FolderSequence(run.walk1)
    with run.timed("build map"):
        encoders = {"semantic": create_encoder("conse"), "localization": create_encoder("effnet-vlad")}
        graph, build = build_map([SequenceInput(map_seq, "walk1")], encoders, progress=progress, log=run.say)
        cloud = scene_cloud_for(map_seq, voxel=0.05)
        attach_scene_cloud(graph, cloud)
        map_path = save_map(graph, run.out / "map.epg")
    stats = graph.build["stats"]
    run.facts["map"] = {"nodes": len(graph), "frames_seen": stats["frames_seen"],
                        "frames_encoded": stats["frames_encoded"], "file_bytes": map_path.stat().st_size,
                        "node_table_bytes": graph.node_table_bytes(), "cloud_points": len(cloud.points)}
    run.report.heading("1. The map")
    seen, encoded = stats["frames_seen"], stats["frames_encoded"]
    run.report.paragraph(
        f"Walk 1 of a {WORLD['rooms']}-room world ({seen} frames at 30 Hz) became {len(graph)} nodes, "
        "one per cell of the 5-D grid (dl 0.4 m, 30 deg x 30 deg); the encoders ran on "
        f"{encoded} frames only ({encoded / seen:.1%}). Node table {graph.node_table_bytes() / 1e3:.1f} kB, "
        f"map file {map_path.stat().st_size / 1e6:.2f} MB (with a {len(cloud.points)}-point scene cloud "
        "for ICP). Encoders: conse (offline ConSE: ImageNet classes only) and effnet-vlad "
        "(EfficientNet-Lite0 VLAD + PCA).")
    return MapSearch(graph, encoders=encoders), cloud, build


def _text_section(run: _DemoRun, search: MapSearch) -> None:
    text, target = TEXT_QUERY
    with run.timed("text query"):
        hits = search.text(text, 4)
    run.report.heading(f'2. Text query: "{text}"')
    run.report.figures([(_thumb(search, h), f"#{i + 1} node {h.node} score {h.score:.3f}; "
                         f"{_share(run.labels, run.walk1, h, target)}") for i, h in enumerate(hits)])
    run.facts["text_query"] = {"top_node": hits[0].node,
                               "target_share": run.labels.share(run.walk1, hits[0].frame, target)}


def _ask_section(run: _DemoRun, search: MapSearch) -> tuple[Disambiguation, str]:
    """The question with two answers: the groups, their rooms, and "which one?"."""
    sentence, target = ASK
    with run.timed("disambiguation"):
        question = extract_query(sentence)
        answer = disambiguate(search, question)
    run.report.heading(f'3. Disambiguation: "{sentence}" -> "{question}"')
    rooms = [_room_of(run.world, g.representative.position) for g in answer.groups]
    run.report.paragraph(
        f"{len(answer.groups)} groups of results whose views do not overlap ({answer.overlap_method} "
        f"IoU): {'the robot asks which one' if answer.ambiguous else 'one answer'}; rooms {rooms}.")
    run.report.figures([(_thumb(search, g.representative), f"[{i + 1}] node {g.representative.node}, "
                         f"room {rooms[i]}, {len(g.members)} views; "
                         f"{_share(run.labels, run.walk1, g.representative, target)}")
                        for i, g in enumerate(answer.groups)])
    run.facts["disambiguation"] = {"groups": len(answer.groups), "rooms": rooms}
    return answer, question


def _image_section(run: _DemoRun, search: MapSearch, query_seq: FolderSequence) -> None:
    query_index = _richest_frame(query_seq, run.world / "walk2")
    query_frame = query_seq.frame(query_index)
    with run.timed("image query"):
        image_hits = search.image(query_frame.image(), 3)
    err = np.linalg.norm(search.graph.positions[image_hits[0].node] - query_frame.pose[:3, 3])
    run.report.heading("4. Image query with a walk-2 frame")
    run.report.figures([(image_data_uri(query_frame.image(), 320), f"query: walk 2 frame {query_index}")]
                       + [(_thumb(search, h), f"#{i + 1} node {h.node} score {h.score:.3f}")
                          for i, h in enumerate(image_hits)])
    run.report.paragraph(f"The top node is {err:.2f} m from where the query was taken.")
    run.facts["image_query"] = {"top1_distance_m": float(err)}


def _navigation_section(run: _DemoRun, search: MapSearch, query_seq: FolderSequence,
                        answer: Disambiguation, question: str) -> Navigation:
    """The user picks the first group; the route there from walk 2's start, drawn top-down."""
    start = query_seq.frame(0).pose[:3, 3]
    goal = answer.groups[0].representative
    with run.timed("navigation"):
        nav = navigate_to(search, goal, start, query=question)
        plot = plot_topdown(search.graph, run.out / "route.png", nav.route.nodes, goal.node, start,
                            title=f"route to the {question} the user picked")
    run.report.heading("5. Navigation: the user picks [1], the robot goes there from walk 2's start")
    run.report.paragraph(
        f"Goal: node {goal.node}, a pose walk 1 really visited "
        f"({_share(run.labels, run.walk1, goal, ASK[1])}). "
        + (f"Route: {len(nav.waypoints)} waypoints along the graph, {nav.length_m:.1f} m "
           f"({nav.start_leg_m:.1f} m from the start to the graph)."
           if nav.route.reachable else "Unreachable from the start."))
    run.report.figures([(file_data_uri(plot, "image/png"), "top-down: nodes, edges, route, goal")], wide=True)
    run.report.figures([(_thumb(search, goal), f"goal node {goal.node}")])
    run.facts["navigation"] = {"reachable": nav.route.reachable, "waypoints": len(nav.waypoints),
                               "length_m": nav.length_m, "start_leg_m": nav.start_leg_m}
    return nav


def _relocalization_section(run: _DemoRun, search: MapSearch, query_seq: FolderSequence,
                            cloud_points: NDArray[np.float32]) -> None:
    with run.timed("re-localization"):
        rows, reloc = _relocalize(search, query_seq, cloud_points)
    run.report.heading("6. Re-localization of walk-2 frames after a 'reboot'")
    config = map_profile(search.graph).bundle_config()
    run.report.paragraph(
        f"Each bundle (the map's re-localization profile): {config.k_b} frames "
        f"{config.stride / 30:.2f} s apart, {config.k_c} candidates each, Spatial Gaussian "
        "Votes (odometry: the walk's relative poses); ICP-bundle refines every candidate "
        "against the scene cloud first. The verdict says whether the map knows the place "
        "(known / unknown / undetermined): act on a pose only when it is known.")
    run.report.table(["walk-2 frame", "simple error", "bundle error", "icp-bundle error", "confidence",
                      "verdict"], rows)
    within = {m: sum(r[f"{m}_m"] <= 0.3 for r in reloc) for m in ("simple", "bundle", "icp_bundle")}
    run.report.paragraph(
        f"Within 0.3 m: simple {within['simple']}/{len(reloc)}, bundle {within['bundle']}/"
        f"{len(reloc)}, ICP-bundle {within['icp_bundle']}/{len(reloc)}. The full benchmark on "
        "this world: epg eval reloc --protocol world --root " + str(run.world))
    run.facts["relocalization"] = reloc


def _timings_section(run: _DemoRun, build: BuildReport) -> Path:
    total, cpu = sum(run.timings.values()), sum(run.cpu.values())
    run.report.heading("Timings")
    run.report.table(["step", "seconds", "CPU seconds"],
                     [[k, f"{v:.1f}", f"{run.cpu.get(k, 0.0):.1f}"] for k, v in run.timings.items()]
                     + [["total", f"{total:.1f}", f"{cpu:.1f}"]])
    run.report.paragraph(f"Build: pose pass {build.pose_pass_s * 1e3:.0f} ms, encoders "
                         + ", ".join(f"{m} {s:.1f} s" for m, s in build.encode_s.items()) + ".")
    return run.report.write(run.out / "report.html")


def _share(labels: Labels, walk: Path, hit: QueryHit, label: str) -> str:
    return f"{label.split(':')[-1]} covers {labels.share(walk, hit.frame, label):.0%} of the view"


def _richest_frame(sequence: FolderSequence, walk: Path) -> int:
    """The walk frame that shows the most different things (a telling image query)."""
    best, best_count = 0, -1
    for i in range(0, sequence.num_frames, 15):
        name = Path(sequence.frame(i).frame_id).with_suffix(".png").name
        image = read_image_file(walk / "labels" / name, cv2.IMREAD_UNCHANGED)
        _, counts = np.unique(image, return_counts=True)
        count = int(np.sum(counts > 0.02 * image.size))
        if count > best_count:
            best, best_count = i, count
    return best


def _room_of(world: Path, position: tuple[float, float, float]) -> int:
    """Index of the room that contains a position (from world.json's room layout)."""
    layout = json.loads((world / "world.json").read_text())["room_layout"]
    for room in layout:
        lo, hi = room["min"], room["max"]
        if lo[0] <= position[0] <= hi[0] and lo[1] <= position[1] <= hi[1]:
            return int(room["index"])
    return -1


def _relocalize(search: MapSearch, sequence: FolderSequence, cloud: np.ndarray
                ) -> tuple[list[list[str | int]], list[dict[str, Any]]]:
    """Simple, bundle and ICP-bundle estimates for bundles centred on RELOC_FRAMES."""
    clouds = FrameClouds(IcpRefiner(cloud))
    encoder = search.encoder("localization")
    rows: list[list[str | int]] = []
    facts: list[dict[str, Any]] = []
    config = map_profile(search.graph).bundle_config()
    half = config.k_b // 2
    span = half * config.stride
    for fraction in RELOC_FRAMES:
        centre = int(np.clip(fraction * sequence.num_frames, span, sequence.num_frames - 1 - span))
        indices = list(range(centre - span, centre + span + 1, config.stride))
        frames = [sequence.frame(i) for i in indices]
        embeddings = encoder.encode([f.image() for f in frames])
        odometry = np.stack([f.pose for f in frames])
        truth = frames[half].pose
        refine = clouds.bundle_refine(indices, frames)
        simple = search.graph.poses[search.search("localization", embeddings[half:half + 1], 1)[0][0].node]
        bundle = bundle_relocalize(search, embeddings, odometry, config)
        icp = bundle_relocalize(search, embeddings, odometry, config, refine)
        errs = [pose_errors(T, truth) for T in (simple, bundle.estimate.pose, icp.estimate.pose)]
        verdict = assess(search.graph, icp.estimate).state
        rows.append([centre] + [f"{e[0][0]:.2f} m / {e[1][0]:.0f} deg" for e in errs]
                    + [f"{icp.estimate.confidence:.2f}", verdict])
        facts.append({"frame": centre, "simple_m": float(errs[0][0][0]), "bundle_m": float(errs[1][0][0]),
                      "icp_bundle_m": float(errs[2][0][0]), "icp_bundle_deg": float(errs[2][1][0]),
                      "verdict": verdict})
    return rows, facts


def _view(search: MapSearch, path: Path, cloud: np.ndarray, nav: Any) -> Path:
    from epg.viz.scene3d import build_scene
    from epg.viz.viewer import export_html

    scene = build_scene(search.graph, scores=search.text_scores("cat"), path=nav.route.nodes,
                        goal=nav.goal.node, points=cloud, max_points=60_000, thumbnails=True,
                        title="epg demo", caption="nodes coloured by the 'cat' query")
    return export_html(scene, path)
