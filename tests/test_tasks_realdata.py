"""Queries, `ask` and navigation on 7-Scenes RedKitchen built with the offline encoders."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import httpx
import numpy as np
import pytest
from browser import BrowserPage, find_chromium

from epg.cli.main import main
from epg.cli.navigate_cmd import NOT_FOUND_EXIT
from epg.data.detect import open_sequence
from epg.graph.storage import load_map
from epg.serve.server import ServerThread
from epg.serve.service import MapService
from epg.tasks.answers import navigate_answer
from epg.tasks.extract import extract_query
from epg.tasks.navigate import navigate
from epg.tasks.query import MapSearch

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
        nav = run_json(capsys, "navigate", str(kitchen_map), "Take me to the kitchen cabinet",
                       f"--from={start[0]},{start[1]},{start[2]}", "--json")
        assert nav["found"] is True
        assert nav["reachable"] and nav["waypoints"][-1]["node"] == nav["goal"]["node"]
        edges = {tuple(sorted(e)) for e in graph.edges.tolist()}
        assert nav["waypoints"][0]["node"] is None  # the leg from the start to the graph
        nodes = [w["node"] for w in nav["waypoints"][1:]]
        assert all(tuple(sorted(p)) in edges for p in itertools.pairwise(nodes))
        assert nav["length_m"] >= np.linalg.norm(graph.positions[nodes[-1]] - start) - 1e-6


BACKPACK = "Take me to my red backpack"


class TestNotFoundIsHonoured:
    """A goal the map does not hold gets no route (CLI, Python, API); an unknown place does not
    move the web app's start point."""

    def test_cli_navigate_refuses_a_goal_the_map_does_not_hold(self, kitchen_map: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
        start = load_map(kitchen_map).positions[0]
        where = f"--from={start[0]},{start[1]},{start[2]}"
        capsys.readouterr()
        assert main(["navigate", str(kitchen_map), BACKPACK, where, "--json"]) == NOT_FOUND_EXIT
        nav = json.loads(capsys.readouterr().out)
        assert nav["found"] is False and nav["reachable"] is False and nav["waypoints"] == []
        assert nav["length_m"] is None and nav["best_relevance"] < nav["threshold"]
        assert "does not hold" in nav["warning"]
        assert main(["navigate", str(kitchen_map), BACKPACK, where]) == NOT_FOUND_EXIT
        assert "not found" in capsys.readouterr().out
        assert main(["navigate", str(kitchen_map), BACKPACK, where, "--anyway", "--json"]) == 0
        anyway = json.loads(capsys.readouterr().out)
        assert anyway["found"] is False and anyway["anyway"] and anyway["reachable"]
        assert anyway["waypoints"][-1]["node"] == anyway["goal"]["node"] and "anyway" in anyway["warning"]

    def test_python_and_api_answer_the_same(self, kitchen_map: Path) -> None:
        search = MapSearch(load_map(kitchen_map))
        start = search.graph.positions[0]
        nav = navigate(search, extract_query(BACKPACK), start)
        assert not nav.found and nav.route.nodes == [] and nav.waypoints == []
        body = {"goal": BACKPACK, "from": {"x": float(start[0]), "y": float(start[1]), "z": float(start[2])}}
        with ServerThread(MapService({"rk": kitchen_map}, device="cpu")) as server, \
                httpx.Client(base_url=server.url, timeout=300) as client:
            api = client.post("/api/navigate", json=body).json()
            anyway = client.post("/api/navigate", json=body | {"anyway": True}).json()
        assert api["found"] is False and api["waypoints"] == [] and api["reachable"] is False
        assert json.dumps(api) == json.dumps(navigate_answer(nav))
        assert anyway["reachable"] and anyway["anyway"]

    @pytest.mark.slow
    @pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (apt-get install chromium)")
    def test_web_app_shows_an_unknown_place_and_keeps_the_start(self, kitchen_map: Path, nerf_fox: Path,
                                                                tmp_path: Path) -> None:
        fox = sorted((nerf_fox / "images").iterdir())[0]
        with ServerThread(MapService({"rk": kitchen_map}, device="cpu")) as server, \
                BrowserPage(tmp_path / "fox.png", width=1360, height=900, timeout_s=240,
                            allow=(server.url + "/",)) as page:
            assert page.open(server.url + "/")
            assert page.wait_for("document.querySelectorAll('#plan circle.node').length > 10", 120)
            start = page.evaluate("document.getElementById('route-info').textContent")
            handle = page.send("Runtime.evaluate", {"expression": "document.getElementById('file')"})
            page.send("DOM.setFileInputFiles",
                      {"files": [str(fox)], "objectId": handle["result"]["objectId"]})
            assert page.wait_for("document.querySelector('#locate .verdict') !== null", 180)
            card = page.evaluate("document.querySelector('#locate .verdict').className")
            text = page.evaluate("document.querySelector('#locate .verdict').textContent")
            assert "verdict-unknown" in card, text
            assert "Unknown place" in text and "Use anyway" in text
            assert page.evaluate("document.getElementById('route-info').textContent") == start
            assert page.click("#locate .use-anyway")
            page.pump(0.5)
            moved = page.evaluate("document.getElementById('route-info').textContent")
            assert "used anyway" in moved
            page.screenshot()
        assert page.result.console_errors == [] and page.result.network_requests == []
