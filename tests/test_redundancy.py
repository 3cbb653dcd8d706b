"""Redundancy index: visible point sets, IoU overlaps, R_o, the Table I sweep and its plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from boxroom import CAMERA, LOW, camera, room_depth, room_points, room_sequence
from scipy import sparse

from epg.cli.main import main as cli_main
from epg.eval.redundancy import (
    PAPER_BYTES_PER_NODE,
    SweepRow,
    graph_overlaps,
    inputs_scene_cloud,
    plot_sweep,
    redundancy_index,
    redundancy_sweep,
    table_markdown,
)
from epg.geometry.points import SceneCloud
from epg.geometry.visibility import VisibilityConfig, overlap_matrix, visibility_matrix, visible_points
from epg.mapping.builder import SequenceInput, build_map

CENTRE = LOW + [2.0, 2.0, 1.5]
EAST = camera(CENTRE, CENTRE + [2.0, 0.0, 0.0])
EAST_NEAR = camera(CENTRE + [-0.2, 0.1, 0.0], CENTRE + [2.0, 0.1, 0.0])
WEST = camera(CENTRE, CENTRE - [2.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def room() -> np.ndarray:
    return room_points(0.05)


def test_same_wall_overlaps_opposite_walls_do_not(room: np.ndarray) -> None:
    V = visibility_matrix(room, np.stack([EAST, EAST_NEAR, WEST]), CAMERA, spacing=0.05)
    O = overlap_matrix(V).toarray()
    assert O[0, 1] > 0.7
    assert O[0, 2] == 0.0 and O[1, 2] == 0.0
    np.testing.assert_allclose(O, O.T)
    assert np.all(np.diag(O) == 0) and O.max() <= 1.0
    east = room[V[0].indices]
    assert np.allclose(east[:, 0], LOW[0] + 4.0)


def test_occluder_hides_the_wall_behind(room: np.ndarray) -> None:
    y, z = np.meshgrid(np.arange(-0.3, 0.3, 0.02), np.arange(-0.3, 0.3, 0.02))
    panel = np.stack([np.full(y.size, CENTRE[0] + 1.0), CENTRE[1] + y.ravel(), CENTRE[2] + z.ravel()], 1)
    scene = np.concatenate([room, panel])
    seen = visible_points(scene, EAST, CAMERA, spacing=0.05)
    behind = ((scene[:, 0] > LOW[0] + 3.9) & (np.abs(scene[:, 1] - CENTRE[1]) < 0.25)
              & (np.abs(scene[:, 2] - CENTRE[2]) < 0.25))
    assert behind.sum() > 50
    assert not np.isin(np.flatnonzero(behind), seen).any()
    assert np.isin(np.arange(len(room), len(scene)), seen).mean() > 0.95


def test_depth_image_occlusion_agrees_with_zbuffer(room: np.ndarray) -> None:
    pose = camera(CENTRE, LOW + [4.0, 3.5, 0.2])
    by_zbuffer = set(visible_points(room, pose, CAMERA, spacing=0.05).tolist())
    by_depth = set(visible_points(room, pose, CAMERA, depth=room_depth(pose)).tolist())
    assert len(by_zbuffer & by_depth) / len(by_zbuffer | by_depth) > 0.8


def test_max_range_and_behind(room: np.ndarray) -> None:
    near = VisibilityConfig(max_range=1.0)
    assert visible_points(room, EAST, CAMERA, near).size == 0
    outside = camera(LOW + [8.0, 2.0, 1.5], LOW + [12.0, 2.0, 1.5])
    assert visible_points(room, outside, CAMERA).size == 0


def test_redundancy_index_counts_pairs() -> None:
    O = np.array([[0.0, 0.6, 0.3], [0.6, 0.0, 0.1], [0.3, 0.1, 0.0]])
    assert redundancy_index(O, 50) == pytest.approx(2 / 3)
    assert redundancy_index(O, 25) == pytest.approx(4 / 3)
    assert redundancy_index(sparse.csr_matrix(O), 25) == pytest.approx(4 / 3)
    assert redundancy_index(np.zeros((0, 0)), 50) == 0.0
    rng = np.random.default_rng(0)
    R = rng.uniform(0, 1, (30, 30))
    R = (R + R.T) / 2
    values = [redundancy_index(R, o) for o in (10, 25, 50, 75, 90)]
    assert values == sorted(values, reverse=True)


def test_iou_of_known_sets() -> None:
    V = sparse.csr_matrix(np.array([[1, 1, 1, 1, 0, 0], [0, 0, 1, 1, 1, 1], [0, 0, 0, 0, 0, 1]],
                                   dtype=bool))
    O = overlap_matrix(V, chunk=2).toarray()
    np.testing.assert_allclose(O, [[0, 2 / 6, 0], [2 / 6, 0, 1 / 4], [0, 1 / 4, 0]], rtol=1e-6)


def test_sweep_table_and_plot(tmp_path: Path) -> None:
    seq = room_sequence(60)
    cloud = inputs_scene_cloud([SequenceInput(seq)], voxel=0.1, every=3, max_depth=6.0)
    settings = [(0.2, 15.0, 15.0), (0.2, 30.0, 30.0), (0.2, 90.0, 90.0)]
    rows = redundancy_sweep([SequenceInput(seq)], cloud, settings, levels=(50, 25, 10),
                            encoder_bytes_per_node=1024)
    nodes = [r.nodes for r in rows]
    assert nodes == sorted(nodes, reverse=True) and nodes[0] > nodes[-1]
    for r in rows:
        assert r.size_bytes == r.nodes * PAPER_BYTES_PER_NODE
        assert r.encoder_size_bytes == r.nodes * 1024
        assert r.r[10] >= r.r[25] >= r.r[50]
    assert rows[0].r[25] >= rows[-1].r[25]
    table = table_markdown(rows, "room")
    assert "| (0.2, π/6, π/6) |" in table and "R_50" in table and "Encoders (MiB)" in table
    assert len(table.splitlines()) == 2 + 2 + len(rows)
    png = plot_sweep(rows, tmp_path / "sweep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_graph_overlaps_use_node_intrinsics() -> None:
    seq = room_sequence(40)
    graph, _ = build_map([SequenceInput(seq)], {}, progress=False)
    cloud = SceneCloud(points=room_points(0.1).astype(np.float32), voxel=0.1)
    O = graph_overlaps(graph, cloud)
    assert O.shape == (len(graph), len(graph))
    assert O.nnz > 0 and O.max() <= 1.0


def test_disambiguation_overlaps_of_selected_nodes() -> None:
    """Disambiguation's overlap (share of the smaller view) is at least the IoU of eq. 5."""
    from epg.tasks.disambiguate import visible_point_overlaps

    graph, _ = build_map([SequenceInput(room_sequence(40))], {}, progress=False)
    nodes = np.array([0, 1, len(graph) - 1])
    O = visible_point_overlaps(graph, nodes, room_points(0.1), max_range=8.0)
    assert O.shape == (3, 3) and np.all(np.diag(O) == 1.0)
    np.testing.assert_allclose(O, O.T)
    full = graph_overlaps(graph, SceneCloud(points=room_points(0.1).astype(np.float32))).toarray()
    assert O[0, 1] >= full[0, 1] - 0.05 and O.max() <= 1.0


def test_row_round_trip() -> None:
    row = SweepRow(0.4, 30.0, 30.0, 10, 25600, None, {50.0: 1.0, 25.0: 2.0}, 0.1)
    assert row.to_dict()["r"] == {"50.0": 1.0, "25.0": 2.0}


@pytest.mark.realdata
def test_redkitchen_redundancy_falls_with_coarser_grids(redkitchen: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["eval", "redundancy", str(redkitchen), "--frames", "0:600", "--setting", "0.2,30,30",
                     "--setting", "0.8,30,30", "--setting", "0.8,60,60", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    r50 = [r["r"]["50.0"] for r in rows]
    r25 = [r["r"]["25.0"] for r in rows]
    assert r50 == sorted(r50, reverse=True) and r25 == sorted(r25, reverse=True)
    assert r25[0] > r25[-1] and rows[0]["nodes"] > rows[-1]["nodes"]
