"""The contracted (chain) graph's routes equal scipy's Dijkstra over the full graph."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from epg.graph.chains import ChainGraph, chain_arrays, chain_graph, chain_route, contract, node_components

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def random_graph(seed: int) -> csr_matrix:
    """Junctions joined by random chains (two-way, one-way, parallel, loops back to their
    junction), pure cycles of chain nodes, self-loops, lone nodes and a second part."""
    rng = np.random.default_rng(seed)
    junctions = int(rng.integers(1, 8))
    src: list[int] = []
    dst: list[int] = []
    n = junctions

    def edge(a: int, b: int, both: bool) -> None:
        src.append(a), dst.append(b)
        if both:
            src.append(b), dst.append(a)

    for _ in range(int(rng.integers(0, 12))):
        a, b = (int(x) for x in rng.integers(0, junctions, 2))
        both = bool(rng.random() < 0.6)
        inner = list(range(n, n + int(rng.integers(0, 6))))
        n += len(inner)
        for u, v in zip([a] + inner, inner + [b]):
            edge(u, v, both)
    for _ in range(int(rng.integers(0, 3))):
        ring = list(range(n, n + int(rng.integers(3, 7))))
        n += len(ring)
        both = bool(rng.random() < 0.5)
        for u, v in zip(ring, ring[1:] + ring[:1]):
            edge(u, v, both)
    for _ in range(int(rng.integers(0, 3))):
        v = int(rng.integers(0, n))
        edge(v, v, False)
    n += int(rng.integers(0, 3))
    w = rng.uniform(0.1, 3.0, len(src))
    return csr_matrix((w, (src, dst)), shape=(n, n))


def city_matrix(blocks: int) -> csr_matrix:
    """The benchmark's street grid as the route adjacency builds it (both ways, summed)."""
    from bench_storage import city_edges, city_lanes

    edges, _, length = city_edges(city_lanes(blocks), blocks)
    n = int(edges.max()) + 1
    w = np.maximum(length.astype(np.float64), 1e-6)
    return csr_matrix((np.concatenate([w, w]), (np.concatenate([edges[:, 0], edges[:, 1]]),
                                                np.concatenate([edges[:, 1], edges[:, 0]]))), shape=(n, n))


def assert_routes_match(matrix: csr_matrix, chains: ChainGraph, pairs: NDArray[np.int64]) -> None:
    """Each pair's route has plain Dijkstra's length and is a walk of existing edges."""
    dense = matrix.toarray() if matrix.shape[0] <= 400 else None
    for start, goal in pairs.tolist():
        truth = dijkstra(matrix, directed=True, indices=start)[goal]
        length, nodes = chain_route(chains, start, goal)
        if not np.isfinite(truth):
            assert not np.isfinite(length) and nodes == []
            continue
        assert length == pytest.approx(truth, rel=1e-9, abs=1e-12)
        assert nodes[0] == start and nodes[-1] == goal
        steps = [matrix[a, b] if dense is None else dense[a, b] for a, b in itertools.pairwise(nodes)]
        assert all(s > 0 for s in steps), (start, goal, nodes)
        assert sum(steps) == pytest.approx(truth, rel=1e-9, abs=1e-12)


class TestContract:
    def test_smoke_a_corridor_keeps_its_two_ends(self) -> None:
        matrix = csr_matrix((np.ones(8), ([0, 1, 2, 3, 1, 2, 3, 4], [1, 2, 3, 4, 0, 1, 2, 3])), shape=(5, 5))
        chains = contract(matrix)
        assert chains.junction.tolist() == [0, 4]
        assert chains.flat.tolist() == [1, 2, 3] and chains.matrix.shape == (3, 3)
        assert chain_route(chains, 1, 4) == (3.0, [1, 2, 3, 4])
        assert chain_route(chains, 3, 1) == (2.0, [3, 2, 1])

    def test_shapes_every_node_is_a_junction_or_on_one_chain(self) -> None:
        chains = contract(random_graph(3))
        n = len(chains.slot)
        assert len(chains.junction) + len(chains.flat) == n
        assert sorted(np.concatenate([chains.junction, chains.flat]).tolist()) == list(range(n))
        assert len(chains.edge_chain) == chains.matrix.nnz
        assert len(chains.ptr) == len(chains.head) + 1 == len(chains.tail) + 1

    @pytest.mark.parametrize("n", [0, 1, 2])
    def test_tiny_maps(self, n: int) -> None:
        for edges in ([], [(0, 1)], [(0, 1), (1, 0)], [(0, 0)]):
            edges = [(a, b) for a, b in edges if max(a, b) < n]
            matrix = csr_matrix((np.ones(len(edges)), ([a for a, _ in edges], [b for _, b in edges])),
                                shape=(n, n))
            chains = contract(matrix)
            pairs = np.array([(s, t) for s in range(n) for t in range(n)], np.int64).reshape(-1, 2)
            assert_routes_match(matrix, chains, pairs)

    def test_a_ring_without_junction_gets_one(self) -> None:
        ring = [0, 1, 2, 3, 4]
        for both in (False, True):
            src = ring + (ring[1:] + ring[:1] if both else [])
            dst = ring[1:] + ring[:1] + (ring if both else [])
            matrix = csr_matrix((np.arange(1.0, len(src) + 1), (src, dst)), shape=(5, 5))
            chains = contract(matrix)
            assert len(chains.junction) == 1
            assert_routes_match(matrix, chains, np.array([(s, t) for s in ring for t in ring]))

    def test_parallel_chains_keep_the_shorter(self) -> None:
        # 0 -> 1 -> 3 (2 + 2) and 0 -> 2 -> 3 (1 + 1), both one-way, plus a junction edge 3 -> 0
        matrix = csr_matrix(([2.0, 2.0, 1.0, 1.0, 5.0], ([0, 1, 0, 2, 3], [1, 3, 2, 3, 0])), shape=(4, 4))
        chains = contract(matrix)
        assert chain_route(chains, 0, 3) == (2.0, [0, 2, 3])
        assert chain_route(chains, 1, 2) == (8.0, [1, 3, 0, 2])

    def test_one_way_chains_are_not_walked_backwards(self) -> None:
        matrix = csr_matrix((np.ones(4), ([0, 1, 2, 3], [1, 2, 3, 4])), shape=(5, 5))
        chains = contract(matrix)
        assert chain_route(chains, 1, 3) == (2.0, [1, 2, 3])
        assert chain_route(chains, 3, 1) == (np.inf, [])


class TestChainRoute:
    def test_smoke_start_equals_goal(self) -> None:
        chains = contract(city_matrix(2), symmetric=True)
        assert chain_route(chains, 3, 3) == (0.0, [3])

    @pytest.mark.parametrize("seed", range(40))
    def test_random_graphs_route_like_dijkstra(self, seed: int) -> None:
        matrix = random_graph(seed)
        chains = contract(matrix)
        n = matrix.shape[0]
        pairs = np.random.default_rng(seed).integers(0, n, size=(min(60, n * n), 2))
        assert_routes_match(matrix, chains, pairs)

    def test_symmetric_contraction_routes_like_dijkstra(self) -> None:
        for seed in range(10):
            half = random_graph(seed)
            matrix = (half + half.T).tocsr()
            pairs = np.random.default_rng(seed).integers(0, matrix.shape[0], size=(30, 2))
            assert_routes_match(matrix, contract(matrix, symmetric=True), pairs)

    def test_a_street_grid_routes_like_dijkstra(self) -> None:
        matrix = city_matrix(4)
        chains = contract(matrix, symmetric=True)
        assert node_components(chains)[0] == 1
        assert len(chains.junction) == 2 * len(chains.head)
        pairs = np.random.default_rng(0).integers(0, matrix.shape[0], size=(40, 2))
        assert_routes_match(matrix, chains, pairs)

    def test_a_limit_below_the_route_finds_nothing(self) -> None:
        matrix = city_matrix(3)
        chains = contract(matrix)
        length, nodes = chain_route(chains, 0, matrix.shape[0] - 1)
        assert nodes and chain_route(chains, 0, matrix.shape[0] - 1, 0.5 * length) == (np.inf, [])

    def test_routes_from_inside_chains_reuse_one_start_row_and_leave_the_matrix_as_it_was(self) -> None:
        matrix = city_matrix(3)
        chains = contract(matrix, symmetric=True)
        inner = chains.flat[::7].tolist()
        before = chains.matrix.copy()
        pairs = np.array([[a, b] for a, b in zip(inner, inner[::-1])])
        assert_routes_match(matrix, chains, pairs)
        row = chains.scratch["start-row"]
        assert_routes_match(matrix, chains, pairs)
        assert chains.scratch["start-row"] is row and not row.lock.locked()
        assert row.indptr[-1] == row.nnz == chains.matrix.nnz
        assert (chains.matrix != before).nnz == 0

    def test_concurrent_routes_from_inside_chains_equal_sequential_ones(self) -> None:
        """A route finding the start row held by another thread copies the matrix instead."""
        from concurrent.futures import ThreadPoolExecutor

        matrix = city_matrix(4)
        chains = contract(matrix, symmetric=True)
        pairs = [(int(a), int(b)) for a, b in zip(chains.flat[::5], chains.flat[::-3])]
        alone = [chain_route(chains, a, b) for a, b in pairs]
        with ThreadPoolExecutor(4) as pool:
            together = list(pool.map(lambda ab: chain_route(chains, *ab), pairs * 4))
        assert together == alone * 4
        row = chains.scratch["start-row"]
        with row.holding([]) as held:
            assert held is not None
            assert [chain_route(chains, a, b) for a, b in pairs] == alone

    def test_bad_input_unknown_nodes(self) -> None:
        chains = contract(city_matrix(2))
        with pytest.raises(IndexError):
            chain_route(chains, len(chains.slot), 0)


class TestNodeComponents:
    @pytest.mark.parametrize("seed", range(20))
    def test_components_are_the_full_graphs(self, seed: int) -> None:
        matrix = random_graph(seed)
        count, labels = node_components(contract(matrix))
        truth_count, truth = connected_components(matrix, directed=False)
        assert count == truth_count and labels.shape == (matrix.shape[0],)
        assert len(set(zip(labels.tolist(), truth.tolist()))) == count
        assert set(labels.tolist()) == set(range(count))

    def test_bad_input_an_empty_graph_has_no_components(self) -> None:
        count, labels = node_components(contract(csr_matrix((0, 0))))
        assert count == 0 and labels.shape == (0,)


class TestChainArrays:
    def test_smoke_a_round_trip_routes_alike(self) -> None:
        matrix = city_matrix(3)
        built = contract(matrix, symmetric=True)
        arrays = chain_arrays(built)
        assert "bwd" not in arrays and all(a.ndim == 1 for a in arrays.values())
        again = chain_graph(arrays, matrix.shape[0])
        assert again.bwd is again.fwd
        for start, goal in np.random.default_rng(0).integers(0, matrix.shape[0], size=(30, 2)).tolist():
            assert chain_route(again, start, goal) == chain_route(built, start, goal)

    @pytest.mark.parametrize("seed", range(10))
    def test_shapes_directed_graphs_keep_their_backward_lengths(self, seed: int) -> None:
        matrix = random_graph(seed)
        built = contract(matrix)
        arrays = chain_arrays(built)
        assert "bwd" in arrays
        again = chain_graph(arrays, matrix.shape[0])
        assert node_components(again)[0] == node_components(built)[0]
        pairs = np.random.default_rng(seed).integers(0, matrix.shape[0], size=(30, 2))
        assert_routes_match(matrix, again, pairs)

    def test_tiny_graphs(self) -> None:
        for n in (0, 1, 2):
            arrays = chain_arrays(contract(csr_matrix((n, n)), symmetric=True))
            assert len(chain_graph(arrays, n).slot) == n

    @pytest.mark.parametrize(("name", "change", "message"), [
        ("flat", lambda a: a + 10_000, "chain nodes"),
        ("flat", lambda a: np.concatenate([a[1:2], a[1:]]), "node slots"),
        ("junction", lambda a: np.concatenate([a[1:2], a[1:]]), "node slots"),
        ("junction", lambda a: -a - 1, "junctions"),
        ("matrix_indices", lambda a: a + 10_000, "matrix columns"),
        ("matrix_indptr", lambda a: a[::-1].copy(), "matrix rows"),
        ("edge_chain", lambda a: a + 10_000, "contracted edges"),
        ("ptr", lambda a: a * 0, "chain offsets"),
        ("fwd", lambda a: -a, "lengths"),
        ("matrix_data", lambda a: a * np.nan, "lengths"),
        ("total", lambda a: a * np.inf, "lengths"),
        ("head", lambda a: a[:-1], "entries"),
        ("tail_fwd", lambda a: a.astype(np.int64), "float"),
        ("flat", lambda a: a.reshape(1, -1), "1-d"),
    ])
    def test_bad_input_out_of_range_arrays_are_refused(self, name: str, change: object, message: str) -> None:
        matrix = city_matrix(2)
        arrays = chain_arrays(contract(matrix, symmetric=True))
        arrays[name] = change(arrays[name])  # type: ignore[operator]
        with pytest.raises(ValueError, match=message):
            chain_graph(arrays, matrix.shape[0])

    def test_shapes_slots_are_rebuilt_not_stored(self) -> None:
        matrix = city_matrix(2)
        built = contract(matrix, symmetric=True)
        arrays = chain_arrays(built)
        assert "slot" not in arrays
        indices = ("edge_chain", "junction", "flat", "ptr", "head", "tail", "labels")
        assert {arrays[n].dtype for n in indices} == {np.dtype(np.int32)}
        arrays["slot"] = np.full(matrix.shape[0], 10**6, np.int64)
        again = chain_graph(arrays, matrix.shape[0])
        np.testing.assert_array_equal(again.slot, built.slot)

    def test_shapes_maps_stored_before_labels_compute_them(self) -> None:
        matrix = city_matrix(3)
        built = contract(matrix, symmetric=True)
        arrays = chain_arrays(built)
        np.testing.assert_array_equal(arrays["labels"], built.labels)
        wide = ("edge_chain", "junction", "flat", "ptr", "head", "tail")
        old = {k: v.astype(np.int64) if k in wide else v for k, v in arrays.items() if k != "labels"}
        old["slot"] = built.slot.astype(np.int64)
        again = chain_graph(old, matrix.shape[0])
        np.testing.assert_array_equal(again.labels, built.labels)
        assert node_components(again)[0] == node_components(built)[0] == 1
        for start, goal in np.random.default_rng(1).integers(0, matrix.shape[0], size=(20, 2)).tolist():
            assert chain_route(again, start, goal) == chain_route(built, start, goal)

    @pytest.mark.parametrize("labels", [lambda a: a + 10_000, lambda a: a[:-1],
                                        lambda a: a.astype(np.float32)])
    def test_bad_input_stored_components_out_of_range(self, labels: object) -> None:
        matrix = city_matrix(2)
        arrays = chain_arrays(contract(matrix, symmetric=True))
        arrays["labels"] = labels(arrays["labels"])  # type: ignore[operator]
        with pytest.raises(ValueError, match="components"):
            chain_graph(arrays, matrix.shape[0])

    def test_bad_input_a_chain_ending_inside_a_chain(self) -> None:
        matrix = city_matrix(2)
        arrays = chain_arrays(contract(matrix, symmetric=True))
        arrays["tail"] = arrays["tail"].copy()
        arrays["tail"][0] = arrays["flat"][-1]
        with pytest.raises(ValueError, match="node slots"):
            chain_graph(arrays, matrix.shape[0])

    def test_bad_input_a_missing_array_or_another_node_count(self) -> None:
        matrix = city_matrix(2)
        arrays = chain_arrays(contract(matrix, symmetric=True))
        with pytest.raises(ValueError, match=r"entries|junctions"):
            chain_graph(arrays, matrix.shape[0] + 1)
        del arrays["ptr"]
        with pytest.raises(ValueError, match="lacks ptr"):
            chain_graph(arrays, matrix.shape[0])
