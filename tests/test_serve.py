"""`epg serve`: the real server (uvicorn on 127.0.0.1, a free port) on a map of a generated world,
every endpoint called with httpx, each bad request, the token rule, and the web app in Chromium."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

import httpx
from browser import BrowserPage, find_chromium

from epg.cli.main import main
from epg.data.folder import FolderSequence
from epg.errors import EpgError
from epg.graph.storage import load_map
from epg.serve.server import ServerThread, check_exposure
from epg.serve.service import MapService, parse_map_specs
from epg.serve.settings import TOKEN_ENV, chosen_token

START = {"x": 0.65, "y": 3.15, "z": 1.5}
"""Where walk 1 of the small world begins."""


@pytest.fixture(scope="module")
def map_file(small_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """walk 1 with ConSE (the demo's semantic encoder: it tells the cat photo), a colour
    histogram for image queries (fast) and a scene cloud for ICP."""
    out = tmp_path_factory.mktemp("serve") / "small.epg"
    assert main(["build", str(small_world / "walk1"), "-o", str(out), "--semantic", "conse",
                 "--localization", "color-histogram", "--scene-cloud", "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def service(map_file: Path) -> MapService:
    return MapService({"small": map_file}, device="cpu")


@pytest.fixture(scope="module")
def server(service: MapService) -> Iterator[ServerThread]:
    with ServerThread(service) as running:
        yield running


@pytest.fixture(scope="module")
def client(server: ServerThread) -> Iterator[Any]:
    with httpx.Client(base_url=server.url, timeout=120) as c:
        yield c


def cli_json(capsys: pytest.CaptureFixture[str], *args: str) -> Any:
    capsys.readouterr()
    status = main(list(args))
    out = capsys.readouterr().out
    assert status in (0, 1, 3), out  # 3: epg navigate's goal is not in the map
    return json.loads(out)


def same_json(a: Any, b: Any) -> bool:
    """Equal values and the same key order."""
    return json.dumps(a) == json.dumps(b)


def frame_bytes(world: Path, index: int, kind: str = "images") -> bytes:
    suffix = ".jpg" if kind == "images" else ".png"
    return (world / "walk1" / kind / f"{index:06d}{suffix}").read_bytes()


def assert_error(reply: Any, status: int, contains: str = "") -> None:
    assert reply.status_code == status, reply.text
    body = reply.json()
    assert list(body) == ["error"] and "\n" not in body["error"] and "Traceback" not in body["error"]
    assert contains.lower() in body["error"].lower(), body["error"]


def test_server_binds_loopback_on_a_free_port(server: ServerThread) -> None:
    assert server.host == "127.0.0.1" and server.port > 0
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+", server.url)


class TestMaps:
    def test_list_and_info_as_epg_info(self, client: Any, map_file: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
        maps = client.get("/api/maps").json()
        loaded_at = maps[0].pop("loaded_at")
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", loaded_at), loaded_at
        assert maps == [{"name": "small", "nodes": len(load_map(map_file)), "file": str(map_file),
                         "encoders": {"semantic": "conse", "localization": "color-histogram"},
                         "scene_cloud": True, "file_bytes": map_file.stat().st_size, "stale": False,
                         "changed": []}]
        info = client.get("/api/maps/small").json()
        assert same_json(info, cli_json(capsys, "info", str(map_file), "--json"))

    def test_floor_plan_of_the_cloud(self, client: Any, map_file: Path) -> None:
        graph = load_map(map_file)
        plan = client.get("/api/maps/small/floorplan").json()
        assert plan["available"] and plan["points"] == len(graph.extras["scene_points"])
        x0, y0, cell = plan["x0"], plan["y0"], plan["cell"]
        xy = graph.positions[:, :2]  # up is +z: the plan is world x, y
        assert (xy[:, 0] > x0).all() and (xy[:, 0] < x0 + plan["width"] * cell).all()
        assert (xy[:, 1] > y0).all() and (xy[:, 1] < y0 + plan["height"] * cell).all()
        png = base64.b64decode(plan["image"].split(",", 1)[1])
        raster = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert raster.shape == (plan["height"], plan["width"], 4) and (raster[..., 3] > 0).mean() > 0.2

    def test_nodes_beyond_the_limit_are_an_even_sample(self, client: Any, map_file: Path) -> None:
        graph = load_map(map_file)
        limit = max(1, len(graph) // 3)
        nodes = client.get("/api/maps/small/nodes", params={"limit": limit}).json()
        stride = -(-len(graph) // limit)
        assert (nodes["total"], nodes["stride"], nodes["sampled"]) == (len(graph), stride, True)
        assert [n["node"] for n in nodes["nodes"]] == list(range(0, len(graph), stride))
        assert len(nodes["nodes"]) <= limit and nodes["edges"] == []

    def test_nodes_in_a_box_and_the_edges_between_them(self, client: Any, map_file: Path) -> None:
        graph = load_map(map_file)
        xy = graph.positions[:, :2]
        (x0, y0), y1, x1 = xy.min(axis=0), xy[:, 1].max(), np.median(xy[:, 0])
        box = {"x0": x0, "y0": y0, "x1": x1, "y1": y1}
        nodes = client.get("/api/maps/small/nodes", params=box).json()
        inside = np.flatnonzero((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
        assert 0 < len(inside) < len(graph)
        assert [n["node"] for n in nodes["nodes"]] == inside.tolist() and nodes["total"] == len(inside)
        listed = graph.node_list(inside)
        assert [{k: n[k] for k in listed[0]} for n in nodes["nodes"]] == listed
        assert listed == [graph.node_list()[i] for i in inside]
        both = np.isin(graph.edges, inside).all(axis=1)
        expected = sorted(map(tuple, graph.edges[both].tolist()))
        assert sorted((e["a"], e["b"]) for e in nodes["edges"]) == expected
        far = {"x0": 1e6, "y0": 1e6, "x1": 2e6, "y1": 2e6}
        empty = client.get("/api/maps/small/nodes", params=far).json()
        assert (empty["nodes"], empty["edges"], empty["total"]) == ([], [], 0)

    def test_bad_input_nodes_box_and_limit(self, client: Any) -> None:
        assert_error(client.get("/api/maps/small/nodes", params={"x0": 0, "y0": 0}), 400, "all four")
        backwards = {"x0": 1, "y0": 0, "x1": 0, "y1": 1}
        assert_error(client.get("/api/maps/small/nodes", params=backwards), 400, "empty")
        for params in ({"limit": 0}, {"limit": 10**9}, {"x0": "nan", "y0": 0, "x1": 1, "y1": 1}):
            reply = client.get("/api/maps/small/nodes", params=params)
            assert 400 <= reply.status_code < 500 and list(reply.json()) == ["error"], reply.text

    def test_nodes_and_thumbnails(self, client: Any, map_file: Path) -> None:
        graph = load_map(map_file)
        nodes = client.get("/api/maps/small/nodes").json()
        assert [n["node"] for n in nodes["nodes"]] == list(range(len(graph)))
        np.testing.assert_allclose([n["position"] for n in nodes["nodes"]], graph.positions, atol=1e-4)
        np.testing.assert_allclose([n["plan"] for n in nodes["nodes"]], graph.positions[:, :2], atol=1e-5)
        listed = graph.node_list()
        assert [{k: n[k] for k in listed[0]} for n in nodes["nodes"]] == listed  # as epg info --nodes
        assert len(nodes["edges"]) == len(graph.edges) > 0
        assert (nodes["total"], nodes["stride"], nodes["sampled"]) == (len(graph), 1, False)
        reply = client.get("/api/maps/small/nodes/3/image", params={"size": 100})
        assert reply.status_code == 200 and reply.headers["content-type"] == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(reply.content, np.uint8), cv2.IMREAD_COLOR)
        assert max(image.shape[:2]) == 100
        assert_error(client.get("/api/maps/small/nodes/999/image"), 404, "no node 999")
        assert_error(client.get("/api/maps/small/nodes/-1/image"), 404, "no node -1")
        assert_error(client.get("/api/maps/small/nodes/3/image", params={"size": 5000}), 400, "size")
        assert_error(client.get("/api/maps/small/nodes/..%2F..%2Fetc%2Fpasswd/image"), 404)


class TestQuery:
    def test_text_query_is_the_cli_answer(self, client: Any, map_file: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
        api = client.post("/api/query", json={"map": "small", "text": "a cat", "k": 4}).json()
        assert same_json(api, cli_json(capsys, "query", str(map_file), "a cat", "-k", "4", "--json"))
        assert len(api["results"]) == 4 and api["kind"] == "text"

    def test_image_query_finds_the_frame_and_is_the_cli_answer(
            self, client: Any, map_file: Path, small_world: Path, capsys: pytest.CaptureFixture[str]) -> None:
        graph = load_map(map_file)
        node = 5
        frame = small_world / "walk1" / graph.frame_paths[node]
        api = client.post("/api/query", data={"k": "3"},
                          files={"image": ("q.jpg", frame.read_bytes(), "image/jpeg")}).json()
        assert api["query"] == "q.jpg" and api["kind"] == "image"
        assert api["results"][0]["node"] == node
        cli = cli_json(capsys, "query", str(map_file), "--image", str(frame), "-k", "3", "--json")
        assert same_json(api | {"query": ""}, cli | {"query": ""})


class TestAskAndNavigate:
    def test_cat_is_in_two_places(self, client: Any, map_file: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
        api = client.post("/api/ask", json={"question": "Where is the cat?"}).json()
        assert api["query"] == "cat" and api["ambiguous"] and len(api["groups"]) == 2
        assert same_json(api, cli_json(capsys, "ask", str(map_file), "Where is the cat?", "--json"))

    def test_route_to_a_chosen_group(self, client: Any) -> None:
        ask = client.post("/api/ask", json={"question": "Where is the cat?"}).json()
        goal = ask["groups"][1]["representative"]["node"]
        nav = client.post("/api/navigate", json={"goal": goal, "from": START}).json()
        assert nav["reachable"] and nav["goal"]["node"] == goal and "alternative" not in nav
        assert nav["waypoints"][-1]["node"] == goal and nav["length_m"] > 1.0

    def test_text_goal_is_the_cli_answer(self, client: Any, map_file: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
        api = client.post("/api/navigate", json={"goal": "Take me to the sofa",
                                                 "from": START | {"yaw_deg": 45.0}}).json()
        cli = cli_json(capsys, "navigate", str(map_file), "Take me to the sofa",
                       f"--from={START['x']},{START['y']},{START['z']},45", "--json")
        assert same_json(api, cli)

    def test_a_goal_the_map_does_not_hold_gets_no_route(self, client: Any, map_file: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
        body = {"goal": "Take me to my red backpack", "from": START}
        api = client.post("/api/navigate", json=body).json()
        assert api["found"] is False and api["reachable"] is False and api["waypoints"] == []
        assert api["best_relevance"] < api["threshold"] and "does not hold" in api["warning"]
        cli = cli_json(capsys, "navigate", str(map_file), body["goal"],
                       f"--from={START['x']},{START['y']},{START['z']}", "--json")
        assert same_json(api, cli)
        anyway = client.post("/api/navigate", json=body | {"anyway": True}).json()
        assert anyway["found"] is False and anyway["anyway"] and anyway["reachable"]
        assert anyway["waypoints"][-1]["node"] == anyway["goal"]["node"]
        german = client.post("/api/navigate", json={"goal": "Wo ist die Katze?", "from": START}).json()
        assert german["found"] is False and german["goal"] is None and german["waypoints"] == []
        assert "English" in german["reason"]
        cli = cli_json(capsys, "navigate", str(map_file), "Wo ist die Katze?",
                       f"--from={START['x']},{START['y']},{START['z']}", "--json")
        assert same_json(german, cli)


class TestLocate:
    def test_one_image_and_with_depth(self, client: Any, map_file: Path, small_world: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
        image = frame_bytes(small_world, 150)
        simple = client.post("/api/locate", files={"image": ("q.jpg", image, "image/jpeg")}).json()
        path = small_world / "walk1" / "images" / "000150.jpg"
        assert same_json(simple, cli_json(capsys, "locate", str(map_file), "--image", str(path), "--json"))
        icp = client.post("/api/locate", files={"image": ("q.jpg", image, "image/jpeg"),
                                                "depth": ("d.png", frame_bytes(small_world, 150, "depth"),
                                                          "image/png")}).json()
        assert icp["method"] == "icp" and icp["refined"] in (True, False)
        truth = FolderSequence(small_world / "walk1").frame(150).pose[:3, 3]
        assert np.linalg.norm(np.array(icp["position"]) - truth) < 0.5

    def test_bundle_with_odometry(self, client: Any, small_world: Path) -> None:
        seq = FolderSequence(small_world / "walk1")
        indices = list(range(140, 190, 10))
        files = [("images", (f"{i}.jpg", frame_bytes(small_world, i), "image/jpeg")) for i in indices]
        poses = [seq.frame(i).pose.tolist() for i in indices]
        reply = client.post("/api/locate", data={"poses": json.dumps(poses), "k": "3"}, files=files)
        answer = reply.json()
        assert reply.status_code == 200, answer
        assert answer["method"] == "bundle" and answer["frame"] == "160.jpg" and answer["modes"] >= 1
        assert np.linalg.norm(np.array(answer["position"]) - seq.frame(160).pose[:3, 3]) < 1.0
        bad = client.post("/api/locate", data={"poses": json.dumps(poses[:2])}, files=files)
        assert_error(bad, 400, "5 finite 4x4")
        assert_error(client.post("/api/locate", files=files), 400, "poses")


class TestBadRequests:
    def test_unknown_map_and_node(self, client: Any) -> None:
        assert_error(client.get("/api/maps/nope"), 404, "no map named 'nope'")
        assert_error(client.post("/api/query", json={"map": "nope", "text": "cat"}), 404, "nope")
        assert_error(client.post("/api/ask", json={"map": "nope", "question": "cat"}), 404, "nope")
        assert_error(client.post("/api/navigate", json={"goal": 10_000, "from": START}), 404, "no node")

    def test_malformed_bodies(self, client: Any) -> None:
        assert_error(client.post("/api/query", content=b"{bad", headers={"content-type": "application/json"}),
                     422, "json")
        assert_error(client.post("/api/query", json={"text": ""}), 422, "text")
        assert_error(client.post("/api/query", json={"text": "cat", "k": 0}), 422, "k")
        assert_error(client.post("/api/query", json={"text": "cat", "evil": 1}), 422, "evil")
        assert_error(client.post("/api/query", json=["cat"]), 422)
        assert_error(client.post("/api/ask", json={}), 422, "question")
        assert_error(client.post("/api/navigate", json={"goal": "sofa"}), 422, "from")
        assert_error(client.post("/api/navigate", json={"goal": 1.5, "from": START}), 422, "goal")
        assert_error(client.post("/api/navigate", json={"goal": "sofa", "from": {"x": "a"}}), 422)
        assert_error(client.post("/api/locate", json={"image": "x"}), 400, "multipart")
        assert_error(client.post("/api/query", data={"text": "cat"}), 422, "json")  # urlencoded, not JSON
        assert_error(client.post("/api/query", files={"k": (None, "3")}), 400, "image")
        many = client.post("/api/query", data={"k": "many"}, files={"image": ("a.jpg", b"x")})
        assert_error(many, 400, "k")
        assert client.get("/api/nothing").status_code == 404

    def test_bad_images(self, client: Any, small_world: Path) -> None:
        assert_error(client.post("/api/query", files={"image": ("x.jpg", b"not an image", "image/jpeg")}),
                     400, "cannot decode")
        assert_error(client.post("/api/locate", files={"image": ("x.png", b"", "image/png")}), 400, "decode")
        colour_as_depth = {"image": ("q.jpg", frame_bytes(small_world, 1), "image/jpeg"),
                           "depth": ("d.jpg", frame_bytes(small_world, 1), "image/jpeg")}
        assert_error(client.post("/api/locate", files=colour_as_depth), 400, "one channel")
        assert_error(client.post("/api/locate", data={"method": "bundle"},
                                 files={"image": ("q.jpg", frame_bytes(small_world, 1))}), 400, "bundle")

    def test_uploads_are_limited(self, client: Any) -> None:
        big = b"\xff" * 21_000_000
        assert_error(client.post("/api/query", files={"image": ("big.jpg", big, "image/jpeg")}), 413, "20 MB")

        def chunks() -> Iterator[bytes]:
            for _ in range(22):
                yield b"x" * 1_000_000

        streamed = client.post("/api/query", content=chunks(), headers={"content-type": "application/json"})
        assert_error(streamed, 413, "upload limit")


class TestSafety:
    def test_token_on_every_api_call(self, service: MapService) -> None:
        with ServerThread(service, token="s3cret") as running, httpx.Client(base_url=running.url) as c:
            assert_error(c.get("/api/maps"), 401, "bearer")
            assert c.get("/api/maps").headers["www-authenticate"] == "Bearer"
            assert_error(c.get("/api/maps", headers={"Authorization": "Bearer wrong"}), 401)
            assert_error(c.post("/api/query", json={"text": "cat"}, headers={"Authorization": "s3cret"}), 401)
            ok = c.get("/api/maps", headers={"Authorization": "Bearer s3cret"})
            assert ok.status_code == 200 and ok.json()[0]["name"] == "small"
            assert c.get("/").status_code == 200

    def test_exposure_rule(self) -> None:
        check_exposure("127.0.0.1", None, False)
        check_exposure("::1", None, False)
        check_exposure("localhost", None, False)
        check_exposure("0.0.0.0", "tok", False)
        check_exposure("0.0.0.0", None, True)
        for host, token, no_auth in (("0.0.0.0", None, False), ("192.168.1.5", None, False),
                                     ("0.0.0.0", "", False), ("0.0.0.0", "t", True)):
            with pytest.raises(EpgError):
                check_exposure(host, token, no_auth)

    def test_cli_refuses_an_open_host_in_one_line(self, map_file: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["serve", str(map_file), "--host", "0.0.0.0"]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "--token" in err[0] and "--no-auth" in err[0]

    def test_the_token_comes_from_a_flag_a_file_or_the_environment(self, tmp_path: Path) -> None:
        """`ps` shows a command line to every user: the token can stay off it."""
        (tmp_path / "token").write_text("  fil3-token\n")
        assert chosen_token("flag", None, environ={TOKEN_ENV: "env"}) == "flag"
        assert chosen_token(None, tmp_path / "token", environ={TOKEN_ENV: "env"}) == "fil3-token"
        assert chosen_token(None, None, environ={TOKEN_ENV: " env-token "}) == "env-token"
        assert chosen_token(None, None, environ={}) is None
        assert chosen_token(None, None, no_auth=True, environ={TOKEN_ENV: "env"}) is None
        (tmp_path / "two").write_text("a\nb\n")
        (tmp_path / "empty").write_text("\n")
        for args, problem in (((None, tmp_path / "missing"), "cannot read"),
                              ((None, tmp_path / "two"), "one line"), ((None, tmp_path / "empty"), "empty"),
                              (("flag", tmp_path / "token"), "contradict")):
            with pytest.raises(EpgError, match=problem):
                chosen_token(*args, environ={})
        with pytest.raises(EpgError, match=TOKEN_ENV):
            chosen_token(None, None, environ={TOKEN_ENV: " "})

    def test_the_cli_serves_with_the_files_or_environments_token(
            self, map_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
            capsys: pytest.CaptureFixture[str]) -> None:
        import epg.serve.server

        started: list[Any] = []
        monkeypatch.setattr(epg.serve.server, "serve",
                            lambda maps, settings, announce: started.append(settings))
        (tmp_path / "token").write_text("fil3-token\n")
        token_file = str(tmp_path / "token")
        assert main(["serve", str(map_file), "--host", "0.0.0.0", "--token-file", token_file]) == 0
        monkeypatch.setenv(TOKEN_ENV, "env-token")
        assert main(["serve", str(map_file), "--host", "0.0.0.0"]) == 0
        assert [s.token for s in started] == ["fil3-token", "env-token"]
        assert main(["serve", str(map_file), "--token-file", str(tmp_path / "missing")]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and "missing" in err[0] and "token file" in err[0]
        with pytest.raises(SystemExit):
            main(["serve", "--help"])
        help_text = capsys.readouterr().out
        assert "--token-file" in help_text and TOKEN_ENV in help_text

    def test_map_names(self, tmp_path: Path) -> None:
        expect = {"rk": Path("a/rk.epg"), "fox": Path("b/x.epg")}
        assert parse_map_specs(["a/rk.epg", "fox=b/x.epg"]) == expect
        with pytest.raises(EpgError, match="two maps"):
            parse_map_specs(["a/rk.epg", "b/rk.epg"])

    def test_page_and_openapi(self, client: Any) -> None:
        page = client.get("/")
        assert page.status_code == 200 and "default-src 'self'" in page.headers["content-security-policy"]
        for asset in re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text):
            assert client.get(asset).status_code == 200
        assert "innerHTML" not in client.get("/static/app.js").text
        schema = client.get("/openapi.json").json()
        assert {"/api/query", "/api/ask", "/api/navigate", "/api/locate", "/api/maps",
                "/api/maps/{name}", "/api/maps/{name}/nodes", "/api/maps/{name}/nodes/{node}/image"} <= set(
            schema["paths"])
        assert "multipart/form-data" in schema["paths"]["/api/query"]["post"]["requestBody"]["content"]
        assert client.get("/docs").status_code == 200


@pytest.mark.slow
def test_cli_serves_until_interrupted(map_file: Path) -> None:
    command = [sys.executable, "-m", "epg.cli.main", "serve", f"kitchen={map_file}", "--port", "0"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = process.stdout.readline() if process.stdout else ""
        match = re.search(r"http://127\.0\.0\.1:\d+", line)
        assert match, line + (process.stderr.read() if process.stderr else "")
        reply = httpx.post(match.group(0) + "/api/query", json={"map": "kitchen", "text": "a cat"},
                           timeout=60)
        assert reply.status_code == 200 and reply.json()["results"]
        process.send_signal(2)
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.mark.slow
@pytest.mark.skipif(find_chromium() is None, reason="Chromium not installed (apt-get install chromium)")
def test_web_app_asks_chooses_and_draws_the_route(server: ServerThread, tmp_path: Path) -> None:
    """Type the question, press Enter, see two groups, click one, see the route; no console
    error and no request beyond the server. EPG_SCREENSHOT=PATH keeps the screenshot."""
    png = tmp_path / "serve.png"
    with BrowserPage(png, width=1360, height=900, timeout_s=120, allow=(server.url + "/",)) as page:
        assert page.open(server.url + "/")
        assert page.wait_for("document.querySelectorAll('#plan circle.node').length > 10", 60)
        assert page.wait_for("document.getElementById('floor-plan') !== null", 30)
        plan_box = page.evaluate("(() => { const r = document.getElementById('floor-plan')"
                                 ".getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; })()")
        assert page.evaluate("document.activeElement.id") == "question"
        page.type_text("Where is the cat?")
        page.press("Enter")
        assert page.wait_for("document.querySelectorAll('.group-card').length > 0", 90)
        assert page.evaluate("document.querySelectorAll('.group-card').length") == 2
        assert "Which one?" in page.evaluate("document.getElementById('answer-title').textContent")
        assert page.wait_for("document.querySelectorAll('.group-card img[src^=\"blob:\"]').length == 2", 30)
        assert page.click(".group-card:nth-child(2)")
        assert page.wait_for("document.querySelector('#route') !== null", 60)
        route = page.evaluate("document.querySelector('#route').getAttribute('points').split(' ').length")
        assert route >= 2
        info = page.evaluate("document.getElementById('route-info').textContent")
        assert re.search(r"Route to node \d+: \d+\.\d\d m", info), info
        assert page.wait_for("document.querySelectorAll('#results img[src^=\"blob:\"]').length > 0", 30)
        page.pump(0.5)
        page.screenshot()
    result = page.result
    assert result.console_errors == []
    assert result.network_requests == []
    image = cv2.imread(str(png))
    assert image.shape[:2] == (900, 1360) and image.std() > 20
    x, y, w, h = (round(v) for v in plan_box)
    assert w > 100 and h > 50
    inside = image[max(y, 0):y + h, max(x, 0):x + w].astype(int)
    floor = (np.abs(inside - (226, 234, 236)).max(axis=2) <= 6).mean()  # BGR of FLOOR_RGBA
    walls = ((inside.max(axis=2) < 200) & (np.ptp(inside, axis=2) < 16)).mean()
    assert floor > 0.2 and walls > 0.01, (floor, walls)
    keep = os.environ.get("EPG_SCREENSHOT")
    if keep:
        shutil.copyfile(png, keep)
