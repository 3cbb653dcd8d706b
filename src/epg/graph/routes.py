"""The contracted route graph kept in a map file, so a fresh process's first route does not
build the adjacency and contract it (issue 33: 4.96 s of a 10 M-node map's first route).

`store_route_graph` (called by `epg index` through `store_indexes`) contracts the map's edges
(`epg.graph.chains`) and keeps the `ChainGraph`'s arrays as extras `route/<name>` (the file's
`extra/route/<name>`: plain numeric tensors, memory-mapped on load and compared with their
checksums on first use) beside `route/source`, a record of the edges they were computed from:
node and edge counts and the CRC-32 of the edge index and lengths as the file stores them.
`stored_route_graph` uses them only while that record matches the map's edges, so a map whose
edges changed since (merged, corrected, loops closed, compacted, cropped: any rewrite, whether
or not it knows of the route graph) is routed on a freshly contracted graph, never a stale one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix

from epg.errors import MapFileError
from epg.graph.chains import ChainGraph, chain_arrays, chain_graph, contract
from epg.graph.epg import ROUTE_PREFIX, EmbeddingPoseGraph
from epg.graph.storage import tensor_checksum

ROUTE_SOURCE = ROUTE_PREFIX + "source"
ROUTE_FILE_PREFIX = "extra/" + ROUTE_PREFIX
"""The map file's tensors of the stored route graph (compared with their checksums on first use)."""
MIN_EDGE_M = 1e-6
"""Length a zero-length edge counts with (Dijkstra needs positive lengths)."""


def route_adjacency(graph: EmbeddingPoseGraph) -> csr_matrix:
    """Symmetric sparse matrix of the edges' lengths (metres, at least `MIN_EDGE_M`)."""
    n = len(graph)
    w = np.maximum(np.asarray(graph.edge_length, dtype=np.float64), MIN_EDGE_M)
    i, j = graph.edges[:, 0], graph.edges[:, 1]
    return csr_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))),
                      shape=(n, n))


def edges_record(graph: EmbeddingPoseGraph) -> NDArray[np.int64]:
    """What a route graph is computed from: [nodes, edges, CRC-32 of the edge index as int32
    pairs, CRC-32 of the lengths as float32] (the file's dtypes; 0.02 s at 10 M nodes)."""
    index = np.ascontiguousarray(graph.edges, dtype=np.int32).reshape(-1, 2)
    length = np.ascontiguousarray(graph.edge_length, dtype=np.float32)
    return np.array([len(graph), len(index), int(tensor_checksum(index), 16),
                     int(tensor_checksum(length), 16)], np.int64)


def drop_route_graph(graph: EmbeddingPoseGraph) -> None:
    """Remove a stored route graph from `graph.extras`."""
    graph.extras = {k: v for k, v in graph.extras.items() if not k.startswith(ROUTE_PREFIX)}


def store_route_graph(graph: EmbeddingPoseGraph) -> ChainGraph:
    """Contract the map's edges and keep the result in `graph.extras` (saved with the map),
    replacing any stored one; returns it."""
    chains = contract(route_adjacency(graph), symmetric=True)
    drop_route_graph(graph)
    graph.extras |= {ROUTE_PREFIX + k: v for k, v in chain_arrays(chains).items()}
    graph.extras[ROUTE_SOURCE] = edges_record(graph)
    return chains


def _stored(graph: EmbeddingPoseGraph) -> dict[str, NDArray[Any]]:
    return {k[len(ROUTE_PREFIX):]: v for k, v in graph.extras.items() if k.startswith(ROUTE_PREFIX)}


def route_graph_state(graph: EmbeddingPoseGraph) -> str:
    """`none`, `stored` (matching the map's edges) or `stale` (computed from other edges: not
    used; `epg index` stores it again)."""
    stored = _stored(graph)
    if not stored:
        return "none"
    source = stored.get("source")
    current = source is not None and np.array_equal(source, edges_record(graph))
    return "stored" if current else "stale"


def stored_route_graph(graph: EmbeddingPoseGraph) -> ChainGraph | None:
    """The route graph stored with `graph` while it matches the map's edges, its arrays as
    loaded (memory-mapped); None when there is none or it is stale. A damaged one (checksum,
    shapes, ranges) is one MapFileError naming the file, never a wrong route."""
    arrays = _stored(graph)
    source = arrays.pop("source", None)
    if source is None or not np.array_equal(graph.checked(ROUTE_FILE_PREFIX + "source", source),
                                            edges_record(graph)):
        return None
    arrays = {k: graph.checked(ROUTE_FILE_PREFIX + k, v) for k, v in arrays.items() if k != "slot"}
    try:
        return chain_graph(arrays, len(graph))
    except ValueError as exc:
        path = graph.source.path if graph.source is not None else None
        raise MapFileError(f"the stored route graph is damaged ({exc}); run 'epg index MAP' to "
                           "store it again", path) from None


def route_chains(graph: EmbeddingPoseGraph) -> ChainGraph:
    """The map's contracted route graph: the stored one when it matches the edges, else built."""
    stored = stored_route_graph(graph)
    return stored if stored is not None else contract(route_adjacency(graph), symmetric=True)
