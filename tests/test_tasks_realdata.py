"""Queries, `ask` and navigation on 7-Scenes RedKitchen built with the offline encoders."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from epg.cli.main import main
from epg.data.detect import open_sequence
from epg.graph.storage import load_map

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def kitchen_map(tmp_path_factory: pytest.TempPathFactory, redkitchen: Path) -> Path:
    root = redkitchen
    out = tmp_path_factory.mktemp("rk") / "rk.epg"
    assert main(["build", str(root), "-o", str(out), "--semantic", "conse",
                 "--localization", "effnet-vlad", "--quiet"]) == 0
    return out


def run_json(capsys: pytest.CaptureFixture, *args: str) -> dict:
    capsys.readouterr()
    assert main(list(args)) in (0, 1)
    return json.loads(capsys.readouterr().out)


class TestRedKitchen:
    def test_image_query_with_frame_750_finds_a_nearby_node(self, kitchen_map: Path, redkitchen: Path,
                                                            capsys: pytest.CaptureFixture) -> None:
        frame = open_sequence(redkitchen).frame(750)
        result = run_json(capsys, "query", str(kitchen_map), "--image", str(frame.image_path), "--json")
        top = result["results"][0]
        assert np.linalg.norm(np.array(top["position"]) - frame.pose[:3, 3]) < 0.8
        assert result["kind"] == "image" and len(result["results"]) == 5

    def test_text_query_and_ask(self, kitchen_map: Path, capsys: pytest.CaptureFixture,
                                tmp_path: Path) -> None:
        result = run_json(capsys, "query", str(kitchen_map), "a coffee mug", "--json",
                          "--save-grid", str(tmp_path / "grid.jpg"))
        scores = [r["score"] for r in result["results"]]
        assert scores == sorted(scores, reverse=True) and (tmp_path / "grid.jpg").stat().st_size > 5000
        ask = run_json(capsys, "ask", str(kitchen_map), "Where is the kitchen cabinet?", "--json")
        assert ask["query"] == "kitchen cabinet" and ask["found"] and len(ask["groups"]) >= 1
        assert ask["groups"][0]["representative"]["node"] == ask["groups"][0]["members"][0]
        absent = run_json(capsys, "ask", str(kitchen_map), "Where is my red backpack?", "--json")
        assert absent["found"] is False

    def test_navigation_waypoints_are_graph_neighbours(self, kitchen_map: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
        graph = load_map(kitchen_map)
        start = graph.positions[0]
        nav = run_json(capsys, "navigate", str(kitchen_map), "the sink",
                       f"--from={start[0]},{start[1]},{start[2]}", "--json")
        assert nav["reachable"] and nav["waypoints"][-1]["node"] == nav["goal"]["node"]
        edges = {tuple(sorted(e)) for e in graph.edges.tolist()}
        assert nav["waypoints"][0]["node"] is None  # the leg from the start to the graph
        nodes = [w["node"] for w in nav["waypoints"][1:]]
        assert all(tuple(sorted(p)) in edges for p in itertools.pairwise(nodes))
        assert nav["length_m"] >= np.linalg.norm(graph.positions[nodes[-1]] - start) - 1e-6
