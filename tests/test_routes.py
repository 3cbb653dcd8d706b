"""The contracted route graph stored in the map file: read back instead of contracted, exactly
the built graph's routes, never used once the edges changed, refused when damaged."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra

from epg.cli.main import main
from epg.errors import MapFileError
from epg.geometry.grid import Grid, GridConfig
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.routes import (
    ROUTE_PREFIX,
    ROUTE_SOURCE,
    route_adjacency,
    route_graph_state,
    store_route_graph,
    stored_route_graph,
)
from epg.graph.storage import load_map, read_header, save_map, verify_map
from epg.tasks.index import ROUTES, store_indexes
from epg.tasks.navigate import components, route_graph, shortest_route

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def street_map(blocks: int = 2) -> EmbeddingPoseGraph:
    """The benchmark's street grid (both lanes of every street, a node per 2 m) as a map
    without embeddings: mostly chains, a few junctions."""
    from bench_storage import city_edges, city_lanes, lane_poses

    lanes = city_lanes(blocks)
    edges, kind, length = city_edges(lanes, blocks)
    n = int(edges.max()) + 1
    poses = lane_poses(lanes, np.arange(n))
    config = GridConfig()
    return EmbeddingPoseGraph(
        grid=config, poses=poses, keys=Grid(config).pose_keys(poses).astype(np.int32),
        timestamps=np.arange(n, dtype=np.float64), frame_index=np.arange(n, dtype=np.int32),
        sequence=np.zeros(n, np.int16), scores=np.zeros(n, np.float32),
        frame_paths=[f"{i}.png" for i in range(n)], edges=edges, edge_kind=kind, edge_length=length,
        sequences=[{"name": "city", "format": "memory", "root": "/nowhere", "offset": [0, 0, 0]}])


def indexed(tmp_path: Path, graph: EmbeddingPoseGraph | None = None) -> Path:
    """A street map with its route graph stored as `epg index` stores it, saved."""
    graph = street_map() if graph is None else graph
    store_indexes(graph)
    return save_map(graph, tmp_path / "m.epg")


def pairs_of(graph: EmbeddingPoseGraph, count: int = 40, seed: int = 0) -> list[list[int]]:
    return np.random.default_rng(seed).integers(0, len(graph), size=(count, 2)).tolist()


def assert_plain_dijkstra(graph: EmbeddingPoseGraph, pairs: list[list[int]]) -> None:
    """Each route has the length of scipy's Dijkstra over the map's edges as they are."""
    full = route_adjacency(graph)
    for start, goal in pairs:
        truth = dijkstra(full, directed=False, indices=start)[goal]
        route = shortest_route(graph, start, goal)
        assert route.length_m == pytest.approx(truth, rel=1e-9) if np.isfinite(truth) else not route.reachable


def flip_byte(path: Path, tensor: str) -> None:
    header, _, data_start = read_header(path)
    begin, end = header[tensor]["data_offsets"]
    data = bytearray(path.read_bytes())
    data[data_start + (begin + end) // 2] ^= 0x40
    path.write_bytes(bytes(data))


class TestStoredRouteGraph:
    def test_smoke_epg_index_stores_it_and_routes_read_it(self, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
        path = save_map(street_map(), tmp_path / "m.epg")
        assert main(["index", str(path)]) == 0
        assert "routes: contracted" in capsys.readouterr().err
        graph = load_map(path)
        assert route_graph_state(graph) == "stored" and not graph.source.checked
        chains = route_graph(graph)
        assert isinstance(chains.flat, np.memmap) and isinstance(chains.fwd, np.memmap)
        assert f"extra/{ROUTE_SOURCE}" in graph.source.checked

    def test_serve_warm_up_reads_it_without_contracting(self, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
        from epg.graph import routes
        from epg.serve.service import MapService

        path = indexed(tmp_path)
        monkeypatch.setattr(routes, "contract", lambda *a, **k: pytest.fail("contracted again"))
        graph = MapService({"m": path}, device="cpu").maps["m"].graph
        assert "route-chains" in graph._derived
        assert shortest_route(graph, 0, len(graph) - 1).reachable

    def test_routes_are_exactly_the_built_graphs(self, tmp_path: Path) -> None:
        stored, built = load_map(indexed(tmp_path)), street_map()
        assert stored_route_graph(stored) is not None and stored_route_graph(built) is None
        for start, goal in pairs_of(built, 60):
            a, b = shortest_route(stored, start, goal), shortest_route(built, start, goal)
            assert (a.nodes, a.length_m) == (b.nodes, b.length_m)
        assert components(stored)[0] == components(built)[0] == 1
        assert_plain_dijkstra(stored, pairs_of(stored, 20, seed=1))

    def test_shapes_what_store_indexes_reports_and_none_removes(self) -> None:
        graph = street_map()
        report = store_indexes(graph)[-1]
        names = [k for k in graph.extras if k.startswith(ROUTE_PREFIX)]
        assert report.modality == ROUTES and report.nodes == len(graph)
        assert report.nbytes == sum(graph.extras[k].nbytes for k in names)
        assert all(graph.extras[k].ndim == 1 and graph.extras[k].dtype.kind in "fi" for k in names)
        assert store_indexes(graph, "none") == [] and route_graph_state(graph) == "none"

    def test_epg_info_says_whether_it_is_stored_and_current(self, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
        path = indexed(tmp_path)
        assert main(["info", str(path)]) == 0
        assert "route graph      stored (the first route reads it" in capsys.readouterr().out
        graph = load_map(path, mmap=False)
        graph.edge_length = (graph.edge_length + 1.0).astype(np.float32)
        assert main(["info", str(save_map(graph, tmp_path / "changed.epg"))]) == 0
        assert "route graph      stored for other edges: not used" in capsys.readouterr().out
        assert main(["info", str(save_map(street_map(), tmp_path / "plain.epg"))]) == 0
        assert "route graph" not in capsys.readouterr().out

    def test_a_map_without_one_builds_it_as_before(self, tmp_path: Path) -> None:
        graph = load_map(save_map(street_map(), tmp_path / "m.epg"))
        assert route_graph_state(graph) == "none"
        assert_plain_dijkstra(graph, pairs_of(graph, 10))


class TestStaleRouteGraph:
    def test_edges_changed_after_epg_index_route_like_dijkstra(self, tmp_path: Path) -> None:
        graph = load_map(indexed(tmp_path), mmap=False)
        stale = route_graph(graph)
        lengths = np.array(graph.edge_length)
        lengths[: len(lengths) // 2] *= 7.0
        graph.edge_length = lengths.astype(np.float32)
        changed = load_map(save_map(graph, tmp_path / "changed.epg"))
        assert route_graph_state(changed) == "stale" and stored_route_graph(changed) is None
        assert route_graph(changed).total != stale.total
        assert_plain_dijkstra(changed, pairs_of(changed))

    def test_an_edge_removed_routes_around_it(self, tmp_path: Path) -> None:
        graph = load_map(indexed(tmp_path), mmap=False)
        keep = np.ones(len(graph.edges), bool)
        keep[::5] = False
        graph.edges, graph.edge_kind, graph.edge_length = (graph.edges[keep], graph.edge_kind[keep],
                                                           graph.edge_length[keep])
        changed = load_map(save_map(graph, tmp_path / "cut.epg"))
        assert route_graph_state(changed) == "stale"
        assert_plain_dijkstra(changed, pairs_of(changed))

    def test_a_cropped_map_does_not_use_the_full_maps(self, tmp_path: Path) -> None:
        graph = load_map(indexed(tmp_path))
        crop = graph.subset(np.arange(0, len(graph), 2))
        crop = load_map(save_map(crop, tmp_path / "crop.epg"))
        assert route_graph_state(crop) == "none" and stored_route_graph(crop) is None
        assert not any(k.startswith("route/") for k in crop.extras), "a crop carries a dead route graph"
        assert_plain_dijkstra(crop, pairs_of(crop))

    def test_a_merged_map_keeps_neither_inputs(self) -> None:
        from epg.mapping.merge import merge_maps

        a, b = street_map(), street_map()
        store_indexes(a), store_indexes(b)
        merged = merge_maps(a, b, offset_b=(90.0, 30.0, 0.0))
        assert len(merged) > len(a) and route_graph_state(merged) == "none"
        assert not any(n.startswith(ROUTE_PREFIX) for n in merged.build["merged"]["dropped_extras"])
        assert_plain_dijkstra(merged, pairs_of(merged))

    def test_storing_again_makes_it_current(self) -> None:
        graph = street_map()
        store_route_graph(graph)
        graph.edge_length = (graph.edge_length * 2.0).astype(np.float32)
        assert route_graph_state(graph) == "stale"
        store_route_graph(graph)
        assert route_graph_state(graph) == "stored"
        assert_plain_dijkstra(graph, pairs_of(graph, 10))


class TestDamagedRouteGraph:
    def test_bad_input_a_flipped_byte_is_one_map_file_error(self, tmp_path: Path) -> None:
        path = indexed(tmp_path)
        flip_byte(path, f"extra/{ROUTE_PREFIX}fwd")
        graph = load_map(path)  # opening does not read the route graph
        with pytest.raises(MapFileError, match="checksum") as caught:
            shortest_route(graph, 0, len(graph) - 1)
        assert str(path) in str(caught.value)
        assert any("route/fwd" in p for p in verify_map(path).problems)

    def test_bad_input_a_flipped_record_byte_is_refused_too(self, tmp_path: Path) -> None:
        path = indexed(tmp_path)
        flip_byte(path, f"extra/{ROUTE_SOURCE}")
        with pytest.raises(MapFileError, match="checksum"):
            components(load_map(path))

    @pytest.mark.parametrize(("name", "value"), [("flat", 10**6), ("junction", -3), ("fwd", np.nan),
                                                 ("matrix_data", -1.0), ("matrix_indices", 10**6)])
    def test_bad_input_hostile_arrays_with_valid_checksums(self, tmp_path: Path, name: str,
                                                           value: float) -> None:
        graph = street_map()
        store_route_graph(graph)
        array = graph.extras[ROUTE_PREFIX + name].copy()
        array[len(array) // 2] = value
        graph.extras[ROUTE_PREFIX + name] = array
        path = save_map(graph, tmp_path / "hostile.epg")
        with pytest.raises(MapFileError, match="stored route graph is damaged") as caught:
            shortest_route(load_map(path), 0, 5)
        assert str(path) in str(caught.value)

    def test_bad_input_the_cli_says_one_line_and_exits_2(
            self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
            capsys: pytest.CaptureFixture[str]) -> None:
        from hardening import register_word_encoder
        from test_tasks import make_map

        register_word_encoder(monkeypatch)
        n = 30
        positions = [[0.4 * i, 0.0, 1.0] for i in range(n)]
        graph = make_map(positions, [[0.4 * i + 1, 0.0, 1.0] for i in range(n)], ["sofa"] * (n - 1) + ["cat"])
        path = indexed(tmp_path, graph)
        assert main(["navigate", str(path), "cat", "--from", "0,0,1", "--json"]) == 0
        flip_byte(path, f"extra/{ROUTE_PREFIX}matrix_data")
        capsys.readouterr()
        assert main(["navigate", str(path), "cat", "--from", "0,0,1"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err and "route/matrix_data" in err
