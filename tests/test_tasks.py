"""Queries, the index, query extraction, disambiguation and navigation."""

from __future__ import annotations

import itertools
import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import numpy as np
import pytest
from fakes import WordEncoder

from epg.cli.main import main
from epg.encoders.base import l2_normalize
from epg.errors import EpgError, MapFileError
from epg.geometry.grid import Grid, GridConfig
from epg.geometry.poses import look_at
from epg.graph.edges import build_edges
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map, save_map
from epg.tasks.disambiguate import disambiguate, frustum_overlaps, group_hits
from epg.tasks.extract import extract_query_llm, query_from_sentence
from epg.tasks.index import EmbeddingIndex
from epg.tasks.navigate import adjacency, components, navigate, nearest_node, route_graph, shortest_route
from epg.tasks.query import MapSearch

INTR = {"fx": 300.0, "fy": 300.0, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}
WORDS = list(WordEncoder.words)


def make_map(positions: list, targets: list, words: list[str], sequence: list[int] | None = None,
             ) -> EmbeddingPoseGraph:
    """Nodes at `positions` looking at `targets`, each 'seeing' the given word; `sequence`
    splits them into separately recorded sequences."""
    poses = np.stack([look_at(p, t, [0, 0, 1]) for p, t in zip(positions, targets)])
    n = len(poses)
    grid_config = GridConfig(dl=0.5)
    grid = Grid(grid_config)
    keys = grid.pose_keys(poses)
    emb = WordEncoder().encode_text(words)
    times = np.arange(n, dtype=float)
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))])
    seq = np.zeros(n, np.int16) if sequence is None else np.asarray(sequence, np.int16)
    edges, kind, length = build_edges(seq, times, arc, keys, poses[:, :3, 3], poses[:, :3, 2], 60.0)
    return EmbeddingPoseGraph(
        grid=grid_config, poses=poses, keys=keys.astype(np.int32), timestamps=times,
        frame_index=np.arange(n, dtype=np.int32), sequence=seq,
        scores=np.zeros(n, np.float32), frame_paths=[f"{i}.png" for i in range(n)],
        embeddings={"semantic": emb.astype(np.float16)},
        encoders={"semantic": {"name": "words", "modality": "semantic", "dim": len(WORDS), "config": {}}},
        edges=edges, edge_kind=kind, edge_length=length,
        sequences=[{"name": f"t{s}", "format": "memory", "root": "/nowhere", "offset": [0, 0, 0],
                    "intrinsics": INTR} for s in range(int(seq.max()) + 1)])


def search_of(graph: EmbeddingPoseGraph) -> MapSearch:
    search = MapSearch(graph, encoders={"semantic": WordEncoder()})
    return search


class TestIndex:
    def test_exact_matches_numpy_brute_force(self) -> None:
        rng = np.random.default_rng(0)
        x = l2_normalize(rng.normal(size=(2000, 64)))
        q = l2_normalize(rng.normal(size=(20, 64)))
        result = EmbeddingIndex(x, "exact").search(q, 10)
        brute = np.argsort(-(q @ x.T), axis=1, kind="stable")[:, :10]
        np.testing.assert_array_equal(result.ids, brute)
        np.testing.assert_allclose(result.scores, np.take_along_axis(q @ x.T, brute, 1), atol=1e-5)

    def test_ivf_recall_on_clustered_data_and_serialisation(self) -> None:
        rng = np.random.default_rng(1)
        centres = l2_normalize(rng.normal(size=(50, 64)))
        x = l2_normalize(centres[rng.integers(0, 50, 20000)] + 0.15 * rng.normal(size=(20000, 64)))
        q = x[:100] + 0.01 * rng.normal(size=(100, 64))
        exact = EmbeddingIndex(x, "exact").search(q, 10).ids
        ivf = EmbeddingIndex(x, "ivf")
        assert ivf.kind == "ivf"
        got = ivf.search(q, 10).ids
        recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(exact, got)])
        assert recall >= 0.9
        again = EmbeddingIndex.from_bytes(ivf.to_bytes())
        np.testing.assert_array_equal(again.search(q, 10).ids, got)

    def test_fastscan_reranks_to_the_exact_answer_and_round_trips_with_its_vectors(self) -> None:
        rng = np.random.default_rng(3)
        places = l2_normalize(rng.normal(size=(300, 64)))
        shared = rng.normal(size=(8, 64)) / np.sqrt(8)
        x = l2_normalize(places[rng.integers(0, 300, 20000)] + 0.6 * rng.normal(size=(20000, 8)) @ shared
                         ).astype(np.float16)
        q = l2_normalize(x[:100].astype(np.float32) + 0.02 * rng.normal(size=(100, 64)))
        exact = EmbeddingIndex(x, "exact").search(q, 10)
        fast = EmbeddingIndex(x, "fastscan")
        assert fast.kind == "fastscan" and fast.index.pq.M == 32
        got = fast.search(q, 10)
        recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(exact.ids, got.ids)])
        assert recall >= 0.95
        top = np.asarray(x[got.ids[:, 0]], np.float32)
        np.testing.assert_allclose(got.scores[:, 0], np.sum(top * q, axis=1), atol=1e-5)
        again = EmbeddingIndex.from_bytes(fast.to_bytes(), vectors=x)
        assert again.kind == "fastscan"
        np.testing.assert_array_equal(again.search(q, 10).ids, got.ids)
        with pytest.raises(MapFileError, match="does not match"):
            EmbeddingIndex.from_bytes(fast.to_bytes(), vectors=x[:10])

    def test_auto_and_small_maps(self) -> None:
        x = l2_normalize(np.random.default_rng(2).normal(size=(10, 8)))
        assert EmbeddingIndex(x, "auto").kind == "exact"
        assert EmbeddingIndex(x, "ivf").kind == "exact"  # too few nodes to cluster
        assert EmbeddingIndex(x, "fastscan").kind == "exact"
        assert EmbeddingIndex(x).search(x[:1], 50).ids.shape == (1, 10)

    def test_bad_input(self) -> None:
        with pytest.raises(EpgError):
            EmbeddingIndex(np.zeros(5), "exact")
        with pytest.raises(EpgError, match="8-d but the map's are 4-d"):
            EmbeddingIndex(np.eye(4), "exact").search(np.ones(8), 1)


class TestExtraction:
    """The rule-based phrasings are in test_extract.py."""

    def test_llm_endpoint_speaks_chat_completions(self) -> None:
        seen = {}

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                seen["path"], seen["body"] = self.path, body
                reply = {"choices": [{"message": {"role": "assistant", "content": " Red backpack.\n"}}]}
                data = json.dumps(reply).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: object) -> None:
                pass

        server = HTTPServer(("127.0.0.1", 0), Handler)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            url = f"http://127.0.0.1:{server.server_port}/v1"
            assert extract_query_llm("Where did I put my red backpack?", url, model="m") == "Red backpack"
            assert seen["path"] == "/v1/chat/completions"
            assert seen["body"]["model"] == "m"
            assert seen["body"]["messages"][-1]["content"] == "Where did I put my red backpack?"
            assert query_from_sentence("Where is it?", url) == "Red backpack"
        finally:
            server.shutdown()

    def test_unreachable_endpoint_is_a_clear_error(self) -> None:
        with pytest.raises(EpgError, match="unreachable"):
            extract_query_llm("where is the sink", "http://127.0.0.1:9/v1", timeout_s=2)


class TestQuery:
    def test_text_query_ranks_and_reports_poses(self) -> None:
        graph = make_map([[0, 0, 1], [3, 0, 1], [6, 0, 1]], [[0, 5, 1], [3, 5, 1], [6, 5, 1]],
                         ["sofa", "cat", "sink"])
        hits = search_of(graph).text("a cat", 2)
        assert hits[0].node == 1
        assert hits[0].position == (3.0, 0.0, 1.0) and hits[0].yaw_deg == pytest.approx(90)
        assert hits[0].frame == "1.png" and hits[0].score > hits[1].score
        assert set(hits[0].to_json()) == {"node", "score", "position", "yaw_deg", "pitch_deg", "frame",
                                          "image", "relevance"}

    def test_missing_embedding_is_a_clear_error(self) -> None:
        graph = make_map([[0, 0, 1]], [[0, 5, 1]], ["sofa"])
        with pytest.raises(MapFileError, match="no localization embeddings"):
            MapSearch(graph).image(np.zeros((8, 8, 3), np.uint8))

    def test_uninstalled_encoder_is_a_clear_error(self) -> None:
        graph = make_map([[0, 0, 1]], [[0, 5, 1]], ["sofa"])
        with pytest.raises(EpgError, match="unknown encoder 'words'"):
            MapSearch(graph).text("sofa")


class TestDisambiguation:
    def test_frustum_overlap(self) -> None:
        graph = make_map([[0, 0, 1], [0.2, 0, 1], [0, 0, 1]], [[0, 5, 1], [0.2, 5, 1], [0, -5, 1]],
                         ["cat", "cat", "cat"])
        o = frustum_overlaps(graph, np.arange(3))
        assert o[0, 1] > 0.5 and o[0, 2] < 0.05
        np.testing.assert_allclose(o, o.T)

    def test_same_thing_in_two_rooms_asks_which_one(self) -> None:
        # two cats far apart (rooms at x=0 and x=20), each seen by two nearby views; a sofa too
        graph = make_map([[0, 0, 1], [0.3, 0, 1], [20, 0, 1], [20.2, 0.1, 1], [10, 0, 1]],
                         [[0, 5, 1], [0.3, 5, 1], [20, 5, 1], [20.2, 5, 1], [10, 5, 1]],
                         ["cat", "cat", "cat", "cat", "sofa"])
        result = disambiguate(search_of(graph), "cat")
        assert result.ambiguous and result.overlap_method == "frustum"
        assert sorted(sorted(m.node for m in g.members) for g in result.groups) == [[0, 1], [2, 3]]
        assert json.dumps(result.to_json())

    def test_one_place_answers_directly(self) -> None:
        graph = make_map([[0, 0, 1], [0.3, 0, 1], [10, 0, 1]], [[0, 5, 1], [0.3, 5, 1], [10, 5, 1]],
                         ["cat", "cat", "sofa"])
        result = disambiguate(search_of(graph), "cat")
        assert not result.ambiguous and result.groups[0].representative.node in (0, 1)

    def test_group_hits_with_a_given_overlap(self) -> None:
        graph = make_map([[0, 0, 1], [1, 0, 1], [2, 0, 1]], [[0, 5, 1]] * 3, ["cat"] * 3)
        hits = search_of(graph).text("cat", 3)
        groups = group_hits(graph, hits, 0.5, lambda g, nodes: np.eye(len(nodes)))
        assert len(groups) == 3


class TestNavigation:
    def corridor(self, gap: bool = False) -> EmbeddingPoseGraph:
        xs = [0, 0.4, 0.8, 1.2, 1.6, 2.0] + ([10.0, 10.4] if gap else [])
        words = ["door", "plant", "plant", "plant", "plant", "sink"] + (["car", "cat"] if gap else [])
        return make_map([[x, 0, 1] for x in xs], [[x + 5, 0, 1] for x in xs], words,
                        [0] * 6 + ([1, 1] if gap else []))

    def test_route_follows_graph_neighbours(self) -> None:
        graph = self.corridor()
        search = search_of(graph)
        nav = navigate(search, "sink", [0.1, 0, 1])
        assert nav.goal.node == 5 and nav.route.start == 0
        assert nav.route.nodes[0] == 0 and nav.route.nodes[-1] == 5
        neighbours = {tuple(sorted(e)) for e in graph.edges.tolist()}
        for a, b in itertools.pairwise(nav.route.nodes):
            assert (min(a, b), max(a, b)) in neighbours
        assert nav.route.length_m == pytest.approx(2.0, abs=1e-5)
        out = nav.to_json()
        assert out["waypoints"][0]["node"] is None and out["waypoints"][1]["node"] == 0
        assert out["length_m"] == pytest.approx(2.1, abs=1e-5) and out["graph_length_m"] == pytest.approx(2.0)

    def test_unreachable_goal_is_reported_with_an_alternative(self) -> None:
        graph = self.corridor(gap=True)
        assert components(graph)[0] == 2
        nav = navigate(search_of(graph), "cat", [0, 0, 1])
        assert not nav.route.reachable and nav.goal.node == 7
        assert nav.alternative is not None and nav.alternative.node != 7
        assert nav.to_json()["reachable"] is False and nav.to_json()["length_m"] is None

    def test_nearest_node_uses_yaw_when_given(self) -> None:
        graph = make_map([[0, 0, 1], [0.05, 0, 1]], [[0, 5, 1], [0.05, -5, 1]], ["cat", "cat"])
        search = search_of(graph)
        assert nearest_node(search, [0.05, 0, 1]) == 1
        assert nearest_node(search, [0.05, 0, 1], yaw_deg=90.0) == 0
        assert shortest_route(graph, 0, 0).nodes == [0]

    @pytest.mark.parametrize("through", ["chunks", "tree"])
    def test_nearest_node_is_the_full_scan(self, through: str, monkeypatch: pytest.MonkeyPatch) -> None:
        import epg.tasks.navigate as navigation

        graph = self.random_walk(500, 3)
        search = search_of(graph)
        rng = np.random.default_rng(0)
        monkeypatch.setattr(navigation, "NEAREST_CHUNK", 7)
        monkeypatch.setattr(navigation, "NEAREST_TREE_MIN", 1 if through == "tree" else 10**9)
        twin = self.random_walk(500, 3)
        twin.poses[250:] = twin.poses[:250]
        assert nearest_node(search_of(twin), twin.positions[260]) == 10, "a tie goes to the first node"
        for _ in range(20):
            p, yaw = graph.positions[rng.integers(500)] + rng.normal(size=3) * 0.2, float(rng.uniform(0, 360))
            cost = np.linalg.norm(graph.positions - p, axis=1)
            assert nearest_node(search, p) == int(np.argmin(cost))
            dyaw = np.abs((search.node_yaw_deg - yaw + 180.0) % 360.0 - 180.0)
            assert nearest_node(search, p, yaw) == int(np.argmin(cost + navigation.YAW_METRES_PER_DEG * dyaw))
        with pytest.raises(EpgError, match="no nodes"):
            nearest_node(search_of(graph.subset(np.zeros(0, np.int64))), [0, 0, 0])

    def test_hits_in_one_pass_are_the_single_hits(self) -> None:
        search = search_of(self.random_walk(60, 4))
        nodes, scores = [5, -1, 0, 59, 5], [0.5, 0.1, 1.2, -3.0, 0.25]
        many = search.hits(nodes, scores, [0.1, 0.2, 0.3, 0.4, 0.5])
        single = [search.hit(n, s, r) for n, s, r in zip(nodes, scores, [0.1, 0.2, 0.3, 0.4, 0.5]) if n >= 0]
        assert many == single and [h.node for h in many] == [5, 0, 59, 5]
        assert [h.score for h in many] == [0.5, 1.0, -1.0, 0.25] and search.hits([], []) == []


    def random_walk(self, n: int, seed: int) -> EmbeddingPoseGraph:
        """A wandering drive with revisits: routes between any two nodes bend around."""
        rng = np.random.default_rng(seed)
        steps = rng.normal(size=(n, 2)) * 0.3
        xy = np.cumsum(steps, axis=0)
        positions = [[x, y, 1.0] for x, y in xy]
        return make_map(positions, [[x + 1, y, 1.0] for x, y, _ in positions], ["cat"] * n)

    def test_the_bounded_search_finds_the_full_dijkstra_route(self) -> None:
        from scipy.sparse.csgraph import dijkstra

        for seed in range(3):
            graph = self.random_walk(300, seed)
            labels = components(graph)[1]
            rng = np.random.default_rng(seed)
            for start, goal in rng.integers(0, len(graph), size=(20, 2)).tolist():
                route = shortest_route(graph, start, goal)
                full = dijkstra(adjacency(graph), directed=False, indices=start)[goal]
                if labels[start] != labels[goal]:
                    assert not route.reachable and not np.isfinite(full)
                    continue
                assert route.nodes[0] == start and route.nodes[-1] == goal
                assert route.length_m == pytest.approx(full, rel=1e-9)

    def test_the_adjacency_is_built_once_per_graph_and_again_for_new_edges(self) -> None:
        graph = self.corridor(gap=True)
        first = adjacency(graph)
        assert adjacency(graph) is first and components(graph) is components(graph)
        chains = route_graph(graph)
        assert route_graph(graph) is chains
        assert shortest_route(graph, 0, 5).reachable and not shortest_route(graph, 0, 7).reachable
        graph.edges = np.concatenate([graph.edges, [[5, 6]]]).astype(np.int32)
        graph.edge_kind = np.concatenate([graph.edge_kind, [1]]).astype(np.uint8)
        graph.edge_length = np.concatenate([graph.edge_length, [8.0]]).astype(np.float32)
        assert adjacency(graph) is not first and components(graph)[0] == 1
        assert route_graph(graph) is not chains
        route = shortest_route(graph, 0, 7)
        assert route.reachable and route.nodes[-3:] == [5, 6, 7]


class TestCommands:
    def test_query_json_and_grid_on_a_built_map(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        from test_cli_build import write_folder_dataset

        data = write_folder_dataset(tmp_path / "d", n=200)
        out = tmp_path / "m.epg"
        assert main(["build", str(data), "-o", str(out), "--quiet", "--semantic", "none",
                     "--localization", "color-histogram"]) == 0
        capsys.readouterr()
        graph = load_map(out)
        image = str(graph.image_path(3))
        assert main(["query", str(out), "--image", image, "-k", "3", "--json",
                     "--save-grid", str(tmp_path / "g.jpg")]) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["results"][0]["node"] == 3 and len(result["results"]) == 3
        assert (tmp_path / "g.jpg").stat().st_size > 1000
        assert main(["index", str(out), "--kind", "exact"]) == 0
        assert "index/localization" in load_map(out).extras
        assert main(["query", str(out), "--image", image, "-k", "1", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["results"][0]["node"] == 3

    def test_navigate_plot(self, tmp_path: Path) -> None:
        graph = self.map_on_disk(tmp_path)
        from epg.viz.topdown import plot_topdown

        png = plot_topdown(graph, tmp_path / "p.png", [0, 1, 2], 2, [0, 0, 1])
        assert png.read_bytes()[:4] == b"\x89PNG"

    def map_on_disk(self, tmp_path: Path) -> EmbeddingPoseGraph:
        graph = TestNavigation().corridor()
        save_map(graph, tmp_path / "c.epg")
        return load_map(tmp_path / "c.epg")
