"""`epg view`: the 3-D scene description, the offline HTML page, the live viewer, and the page
rendered in headless Chromium (skipped when Chromium is not installed)."""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import cv2
import fakes
import numpy as np
import pytest
from browser import find_chromium, render_in_browser

from epg.cli.main import main
from epg.encoders import base as encoder_base
from epg.encoders.base import l2_normalize
from epg.geometry.grid import AngularPartition, Grid, GridConfig
from epg.geometry.poses import look_at
from epg.graph.edges import build_edges
from epg.graph.epg import EDGE_KINDS, EmbeddingPoseGraph
from epg.graph.storage import load_map, save_map
from epg.tasks.navigate import navigate
from epg.tasks.query import MapSearch
from epg.viz.scene3d import (
    ARC_STEPS_PER_TURN,
    FRUSTUM_SEGMENTS,
    SCORE_COLORMAP,
    SCORE_RANGE,
    THUMBNAIL_WIDTHS,
    build_scene,
    colormap_rgb,
    nice_step,
    node_thumbnails,
    partition_sphere,
    score_colors,
    text_scores,
    time_colors,
)
from epg.viz.viewer import LEGEND_WIDTH_PX, export_html, serve, text_query_problem

WORDS = ["sofa", "sink", "door", "plant"]
"""What each wall shows: +y, -x, -y, +x."""
INTR = {"fx": 250.0, "fy": 250.0, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}
ROOM = (3.0, 2.5, 2.6)
"""Half width (x), half depth (y) and height (z) of the room, metres."""
START = (-2.0, -1.5, 1.3)


class WordEncoder(fakes.WordEncoder):
    """A stand-in text-capable semantic encoder: one dimension per wall word."""

    name = "view-test-words"
    words = tuple(WORDS)


def wall_word(direction: np.ndarray) -> str:
    x, y = direction[0], direction[1]
    if abs(y) * ROOM[0] >= abs(x) * ROOM[1]:
        return WORDS[0] if y > 0 else WORDS[2]
    return WORDS[3] if x > 0 else WORDS[1]


def room_cloud(n: int = 30_000, seed: int = 0) -> np.ndarray:
    """Points on the floor and the four walls of the room."""
    rng = np.random.default_rng(seed)
    hx, hy, h = ROOM
    u = rng.uniform(size=(n, 3))
    side = rng.integers(0, 5, n)
    p = np.empty((n, 3))
    p[:, 0] = (2 * u[:, 0] - 1) * hx
    p[:, 1] = (2 * u[:, 1] - 1) * hy
    p[:, 2] = u[:, 2] * h
    p[side == 0, 2] = 0.0
    p[side == 1, 0], p[side == 2, 0] = hx, -hx
    p[side == 3, 1], p[side == 4, 1] = hy, -hy
    return p.astype(np.float32)


def room_map(semantic: bool = True, cloud: bool = True) -> EmbeddingPoseGraph:
    """Two loops around a room (two heights), looking at the walls; semantic embeddings name
    the wall each node sees."""
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rings = []
    for height, turn in ((1.3, 0.9), (1.6, 0.5)):
        pos = np.stack([2.0 * np.cos(t), 1.6 * np.sin(t), np.full_like(t, height)], axis=1)
        view = np.stack([np.cos(t + turn), np.sin(t + turn), np.full_like(t, -0.15)], axis=1)
        rings.append((pos, pos + view))
    positions = np.concatenate([r[0] for r in rings])
    targets = np.concatenate([r[1] for r in rings])
    poses = np.stack([look_at(p, q, [0, 0, 1]) for p, q in zip(positions, targets)])
    n = len(poses)
    grid_config = GridConfig(dl=0.5)
    keys = Grid(grid_config).pose_keys(poses)
    seq = np.repeat(np.arange(2, dtype=np.int16), n // 2)
    times = np.arange(n, dtype=float)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(steps)])
    edges, kind, length = build_edges(seq, times, arc, keys, positions, poses[:, :3, 2], 60.0)
    embeddings, encoders = {}, {}
    if semantic:
        words = [wall_word(d) for d in poses[:, :3, 2]]
        embeddings["semantic"] = WordEncoder().encode_text(words).astype(np.float16)
        encoders["semantic"] = WordEncoder().describe()
    return EmbeddingPoseGraph(
        grid=grid_config, poses=poses, keys=keys.astype(np.int32), timestamps=times,
        frame_index=np.arange(n, dtype=np.int32), sequence=seq, scores=np.zeros(n, np.float32),
        frame_paths=[f"{i}.png" for i in range(n)], embeddings=embeddings, encoders=encoders,
        edges=edges, edge_kind=kind, edge_length=length,
        sequences=[{"name": f"loop{s}", "format": "memory", "root": "/nowhere", "offset": [0, 0, 0],
                    "intrinsics": INTR} for s in range(2)],
        extras={"scene_points": room_cloud()} if cloud else {})


@pytest.fixture
def words_registered(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the test encoder loadable by name, as an installed plugin would be."""
    real = encoder_base.registered_encoders
    monkeypatch.setattr(encoder_base, "registered_encoders",
                        lambda: real() | {WordEncoder.name: WordEncoder})


@pytest.fixture
def map_file(tmp_path: Path) -> Path:
    return save_map(room_map(), tmp_path / "room.epg")


def route_scene(graph: EmbeddingPoseGraph):
    search = MapSearch(graph, encoders={"semantic": WordEncoder()})
    nav = navigate(search, "sofa", START)
    return build_scene(graph, scores=text_scores(search, "sofa"), path=nav.route.nodes,
                       goal=nav.goal.node, start=START, caption='route to "sofa"'), nav


class TestScene:
    def test_one_frustum_per_node_edges_and_path(self) -> None:
        graph = room_map()
        scene, nav = route_scene(graph)
        n = len(graph)
        assert scene.num_nodes == n and scene.frustum_unit.shape == (n, FRUSTUM_SEGMENTS, 2, 3)
        assert scene.frustums().shape == (n * FRUSTUM_SEGMENTS, 2, 3)
        assert scene.frustum_colors().shape == (n * FRUSTUM_SEGMENTS, 2, 3)
        for kind, name in EDGE_KINDS.items():
            assert len(scene.edges[name]) == int((graph.edge_kind == kind).sum())
        assert len(scene.edges["traversal"]) > 0 and len(scene.edges["spatial"]) > 0
        assert len(nav.route.nodes) >= 2 and scene.goal == nav.route.nodes[-1]
        assert scene.path_segments.shape == (len(nav.route.nodes) - 1, 2, 3)
        route = graph.positions[nav.route.nodes]
        np.testing.assert_allclose(scene.path_segments[:, 0], route[:-1], atol=1e-5)
        np.testing.assert_allclose(scene.path_segments[:, 1], route[1:], atol=1e-5)

    def test_frustums_start_at_the_node_and_look_along_its_direction(self) -> None:
        graph = room_map()
        scene = build_scene(graph, frustum_scale=0.3)
        seg = scene.frustums().reshape(len(graph), FRUSTUM_SEGMENTS, 2, 3)
        np.testing.assert_allclose(seg[:, :4, 0], np.repeat(graph.positions[:, None], 4, 1), atol=1e-5)
        depth = np.einsum("nkc,nc->nk", seg[:, :4, 1] - graph.positions[:, None], graph.directions)
        np.testing.assert_allclose(depth, 0.3, atol=1e-5)
        double = scene.frustums(0.6).reshape(seg.shape) - graph.positions[:, None, None]
        np.testing.assert_allclose(double, 2 * (seg - graph.positions[:, None, None]), atol=1e-5)
        assert build_scene(graph).frustum_scale == pytest.approx(0.5 * graph.grid.dl)

    def test_colours_follow_scores_and_time_without(self) -> None:
        graph = room_map()
        plain = build_scene(graph)
        assert plain.scores is None and plain.color_meaning == "time"
        np.testing.assert_array_equal(plain.node_colors, time_colors(graph))
        order = np.lexsort((graph.timestamps, graph.sequence))
        first, last = plain.node_colors[order[0]].astype(int), plain.node_colors[order[-1]].astype(int)
        assert first[2] > first[1] and last[1] > last[2]
        scores = np.linspace(-1, 1, len(graph))[::-1].copy()
        scene = build_scene(graph, scores=scores)
        expect = colormap_rgb((scores + 1) / 2, SCORE_COLORMAP, SCORE_RANGE)
        np.testing.assert_array_equal(scene.node_colors, expect)
        hot, cold = scene.node_colors[0].astype(int), scene.node_colors[-1].astype(int)
        assert hot[0] > hot[2] and cold[2] > cold[0]
        np.testing.assert_array_equal(scene.frustum_colors()[::FRUSTUM_SEGMENTS, 0], scene.node_colors)
        with pytest.raises(ValueError):
            build_scene(graph, scores=scores[:-1])

    @pytest.mark.parametrize(("dtheta", "dphi"), [(30, 30), (45, 20), (20, 45), (60, 90), (10, 15)])
    def test_partition_sphere_has_one_centre_per_cell(self, dtheta: float, dphi: float) -> None:
        grid = GridConfig(dl=1.0, dtheta_deg=dtheta, dphi_deg=dphi)
        angles = AngularPartition(grid.dphi, grid.dtheta)
        rng = np.random.default_rng(0)
        d = l2_normalize(rng.normal(size=(500, 3)))
        keys = Grid(grid).keys(np.zeros((500, 3)), d)
        sphere = partition_sphere(grid, centre=(1, 2, 3), radius=0.5, keys=keys)
        assert sphere.num_cells == angles.num_cells
        np.testing.assert_allclose(np.linalg.norm(sphere.cell_centres - [1, 2, 3], axis=1), 0.5, atol=1e-5)
        assert sphere.cell_counts.sum() == 500
        expect = np.zeros(angles.num_cells, int)
        offsets = np.concatenate([[0], np.cumsum(angles.cells_per_ring)[:-1]])
        np.add.at(expect, offsets[keys[:, 3] - angles.l_min] + keys[:, 4], 1)
        np.testing.assert_array_equal(sphere.cell_counts, expect)
        assert len(sphere.ring_segments) == (angles.l_max - angles.l_min) * ARC_STEPS_PER_TURN
        meridians = sum(c for c in angles.cells_per_ring.tolist() if c > 1)
        assert sphere.num_meridians == meridians
        assert (len(sphere.cell_segments) > 0) == (meridians > 0)

    def test_partition_placed_beside_the_map(self) -> None:
        graph = room_map()
        assert build_scene(graph).partition is None
        scene = build_scene(graph, partition=True)
        assert scene.partition is not None
        p = scene.partition
        assert p.centre[0] - p.radius > max(graph.positions[:, 0].max(), scene.points[:, 0].max())
        assert build_scene(graph, partition=False).partition is None

    def test_camera_fits_the_map_not_the_diagram(self) -> None:
        graph = room_map()
        scene = build_scene(graph, partition=True)
        lo, hi = scene.bounds()
        assert scene.partition is not None and hi[0] < scene.partition.centre[0]
        eye, target = scene.camera_view(50.0)
        radius = np.linalg.norm(hi - lo) / 2
        distance = np.linalg.norm(eye - target)
        assert radius / np.sin(np.radians(25)) <= distance <= 1.2 * radius / np.sin(np.radians(25))
        assert (eye - target) @ scene.up > 0

    def test_floor_grid_has_a_round_scale_under_the_map(self) -> None:
        graph = room_map()
        scene = build_scene(graph)
        floor = scene.floor
        assert floor is not None and floor.cell in (0.5, 1.0, 2.0)
        lowest = min(graph.positions[:, 2].min(), np.percentile(scene.points[:, 2], 1))
        assert floor.centre[2] <= lowest + 1e-6
        cells = floor.size / floor.cell
        assert floor.size >= np.ptp(graph.positions[:, 0]) and cells == pytest.approx(round(cells))
        assert [nice_step(x) for x in (3.0, 7.0, 14.0, 0.3)] == pytest.approx([0.5, 1.0, 2.0, 0.05])

    def test_thumbnails_fit_the_budget(self, tmp_path: Path) -> None:
        from test_cli_build import write_folder_dataset

        from epg.cli.main import main as cli

        data = write_folder_dataset(tmp_path / "d", n=120)
        assert cli(["build", str(data), "-o", str(tmp_path / "m.epg"), "--quiet"]) == 0
        graph = load_map(tmp_path / "m.epg")
        every = node_thumbnails(graph, budget_bytes=10_000_000)
        assert len(every.images) == len(graph) and every.width == THUMBNAIL_WIDTHS[0]
        tight = node_thumbnails(graph, budget_bytes=2500)
        assert 0 < len(tight.images) < len(graph) and tight.width == THUMBNAIL_WIDTHS[-1]
        assert node_thumbnails(room_map()).images == {}
        scene = build_scene(graph, thumbnails=True)
        page = export_html(scene, tmp_path / "v.html").read_text(encoding="utf-8")
        assert "node images: " in page and "floor grid: " in page and "time along the walk" in page
        viewer = serve(scene, port=0, host="127.0.0.1", search=MapSearch(graph))
        try:
            assert set(viewer.handles.images) == set(scene.thumbnails.images)
            viewer.show_node(1)
            assert viewer.shown_node == 1 and viewer._node_image.visible
            assert np.asarray(viewer._node_image.image).shape == (48, 64, 3)
        finally:
            viewer.stop()

    def test_cloud_is_subsampled_and_coloured_by_height(self) -> None:
        graph = room_map()
        full = graph.extras["scene_points"]
        scene = build_scene(graph, max_points=1000)
        assert scene.points.shape == (1000, 3) and scene.point_colors.shape == (1000, 3)
        rows = {tuple(r) for r in full.tolist()}
        assert all(tuple(r) in rows for r in scene.points.tolist())
        np.testing.assert_array_equal(build_scene(graph, max_points=1000).points, scene.points)
        low, high = np.argmin(scene.points[:, 2]), np.argmax(scene.points[:, 2])
        assert not np.array_equal(scene.point_colors[low], scene.point_colors[high])
        other = np.zeros((10, 3), np.float32)
        assert build_scene(graph, points=other).points.shape == (10, 3)
        assert len(build_scene(room_map(cloud=False)).points) == 0

    def test_cloud_is_cut_above_the_highest_camera(self) -> None:
        graph = room_map()
        top = graph.positions[:, 2].max()
        full = build_scene(graph, max_points=10**6, clip_ceiling=False).points
        cut = build_scene(graph, max_points=10**6).points
        assert full[:, 2].max() > top + 0.5 and cut[:, 2].max() <= top
        assert len(cut) == int((full[:, 2] <= top).sum())


def offline_violations(page: str) -> list[str]:
    """Script, stylesheet, image or frame references that would load from the network."""
    pattern = (r"<(?:script|link|img|iframe|source)\b[^>]*\b(?:src|href)\s*=\s*[\"']?\s*"
               r"(?:https?:)?//[^\"'\s>]*")
    found = re.findall(pattern, page, flags=re.IGNORECASE)
    found += re.findall(r"@import\s+(?:url\()?[\"']?https?://[^\"')\s]*", page, flags=re.IGNORECASE)
    return found


class TestHtml:
    def test_view_html_is_self_contained(self, map_file: Path, tmp_path: Path) -> None:
        out = tmp_path / "view.html"
        assert main(["view", str(map_file), "--html", str(out)]) == 0
        page = out.read_text(encoding="utf-8")
        assert offline_violations(page) == []
        assert "__VISER_EMBED_DATA__" in page and 'id="epg-legend"' in page
        assert "<title>room.epg: 48 nodes</title>" in page
        assert sorted(p.name for p in tmp_path.iterdir()) == ["room.epg", "view.html"]

    def test_offline_check_catches_network_references(self) -> None:
        assert offline_violations('<script src="https://cdn.example.com/x.js"></script>')
        assert offline_violations("<link rel=stylesheet href=//fonts.example.com/a.css>")
        assert not offline_violations('<a href="https://github.com/">link</a><script>x=1</script>')

    def test_query_and_route(self, map_file: Path, tmp_path: Path, words_registered: None,
                             capsys: pytest.CaptureFixture[str]) -> None:
        out = tmp_path / "route.html"
        start = ",".join(map(str, START))
        assert main(["view", str(map_file), "--html", str(out), "--query", "plant",
                     f"--route-from={start}", "--route-to", "take me to the sofa"]) == 0
        page = out.read_text(encoding="utf-8")
        assert 'relevance to &quot;plant&quot;' in page and "route to &quot;sofa&quot;" in page
        assert "wrote" in capsys.readouterr().err

    def test_cloud_file_and_point_budget(self, tmp_path: Path) -> None:
        path = save_map(room_map(cloud=False), tmp_path / "bare.epg")
        cloud = tmp_path / "cloud.npz"
        np.savez(cloud, points=room_cloud(5000))
        out = tmp_path / "c.html"
        assert main(["view", str(path), "--html", str(out), "--cloud", str(cloud), "--max-points", "500",
                     "--no-partition", "--frustum-size", "0.3"]) == 0
        assert "scene cloud: 500 points" in out.read_text(encoding="utf-8")

    def test_query_needs_a_semantic_encoder(self, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
        path = save_map(room_map(semantic=False), tmp_path / "plain.epg")
        out = tmp_path / "v.html"
        assert main(["view", str(path), "--html", str(out), "--query", "sofa"]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "no semantic embeddings" in err[0]
        assert not out.exists()

    def test_route_options_go_together(self, map_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["view", str(map_file), "--html", "x.html", "--route-to", "sofa"]) == 2
        assert "go together" in capsys.readouterr().err


class TestLiveViewer:
    def test_serves_the_client_on_a_free_port_and_answers_queries(self) -> None:
        graph = room_map()
        search = MapSearch(graph, encoders={"semantic": WordEncoder()})
        assert text_query_problem(search) is None
        assert "no semantic embeddings" in (text_query_problem(MapSearch(room_map(semantic=False))) or "")
        scene = build_scene(graph)
        viewer = serve(scene, port=0, host="127.0.0.1", search=search, k=3)
        try:
            assert re.fullmatch(r"http://127\.0\.0\.1:\d+", viewer.url) and not viewer.url.endswith(":0")
            with urllib.request.urlopen(viewer.url, timeout=20) as reply:
                page = reply.read().decode("utf-8", "replace")
            assert reply.status == 200 and "<html" in page.lower()
            top = viewer.query("the sofa")
            assert len(top) == 3 and all(wall_word(graph.directions[n]) == "sofa" for n, _ in top)
            colors = np.asarray(viewer.handles.frustums.colors)[::FRUSTUM_SEGMENTS, 0]
            np.testing.assert_array_equal(colors, score_colors(text_scores(search, "the sofa"), len(graph)))
            assert viewer.query("") == []
            np.testing.assert_array_equal(np.asarray(viewer.handles.frustums.colors), scene.frustum_colors())
            viewer.set_frustum_size(1.0)
            np.testing.assert_allclose(np.asarray(viewer.handles.frustums.points), scene.frustums(1.0))
            viewer.show_layer("cloud", False)
            assert not viewer.handles.layers["cloud"][0].visible
            assert viewer.handles.layers["floor"]
        finally:
            viewer.stop()

    @pytest.mark.slow
    def test_cli_prints_the_url_and_stops_on_ctrl_c(self, map_file: Path) -> None:
        """Also when started with SIGINT ignored, as a script's background job is (`epg view &`):
        Python then installs no KeyboardInterrupt of its own."""
        command = [sys.executable, "-m", "epg.cli.main", "view", str(map_file), "--port", "0"]
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
        errors: list[str] = []
        reader = threading.Thread(target=lambda: errors.extend(process.stderr or []), daemon=True)
        reader.start()
        try:
            line = process.stdout.readline() if process.stdout else ""
            match = re.search(r"http://[\w.]+:\d+", line)
            assert match, line
            with urllib.request.urlopen(match.group(0), timeout=20) as reply:
                assert reply.status == 200
            process.send_signal(signal.SIGINT)
            try:
                code = process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                code = None
            assert code == 0, f"exit {code}; stderr: {''.join(errors)[-2000:]}"
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()


def coloured_fraction(image: np.ndarray) -> float:
    """Fraction of pixels that are clearly not grey (max - min channel > 60)."""
    spread = image.max(axis=2).astype(int) - image.min(axis=2).astype(int)
    return float((spread > 60).mean())


@pytest.mark.slow
@pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (apt-get install chromium)")
def test_page_renders_in_headless_chromium(tmp_path: Path) -> None:
    scene, _ = route_scene(room_map())
    page = export_html(scene, tmp_path / "view.html")
    result = render_in_browser(
        page, tmp_path / "view.png", width=1280, height=800, settle_s=3.0,
        ready_js="document.querySelectorAll('canvas').length > 0",
        evaluate={"canvases": "document.querySelectorAll('canvas').length",
                  "canvas_box": "(() => { const r = [...document.querySelectorAll('canvas')]"
                                ".map(c => c.getBoundingClientRect()).sort((a, b) => b.width * b.height"
                                " - a.width * a.height)[0]; return r ? [r.x, r.y, r.width, r.height]"
                                " : null })()",
                  "legend": "document.getElementById('epg-legend') !== null"})
    assert result.console_errors == []
    assert result.network_requests == []
    assert result.ready and result.evaluations["canvases"] >= 1 and result.evaluations["legend"]
    image = cv2.cvtColor(cv2.imread(str(result.screenshot_path)), cv2.COLOR_BGR2RGB)
    assert image.shape[:2] == (800, 1280)
    assert image.std() > 10.0
    x, y, w, h = (round(v) for v in result.evaluations["canvas_box"])
    assert w > 600 and h > 400
    assert x >= LEGEND_WIDTH_PX - 1  # the legend is beside the map, not over it
    centre = image[y + h // 4: y + 3 * h // 4, x + w // 4: x + 3 * w // 4]
    assert coloured_fraction(centre) > 0.01
    assert math.isfinite(float(centre.std())) and centre.std() > 10.0


@pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (apt-get install chromium)")
def test_browser_helper_reports_errors_and_network_requests(tmp_path: Path) -> None:
    page = tmp_path / "bad.html"
    page.write_text("<html><head><script src='https://cdn.example.invalid/lib.js'></script></head>"
                    "<body style='background:#fff'><p>hello</p><script>console.error('boom');"
                    "undefinedFunction();</script></body></html>")
    result = render_in_browser(page, tmp_path / "bad.png", settle_s=0.2, stable=False,
                               evaluate={"text": "document.body.innerText"})
    assert result.evaluations["text"] == "hello"
    assert result.network_requests == ["https://cdn.example.invalid/lib.js"]
    assert any("boom" in e for e in result.console_errors)
    assert any("undefinedFunction" in e for e in result.console_errors)
    assert (tmp_path / "bad.png").stat().st_size > 0
