"""Routes over a contracted graph: the junctions of a node graph, one edge per chain between them.

Most nodes of a pose graph lie on chains (a corridor, a street lane between two crossings):
they have exactly two neighbours and pass a route straight through. `contract` keeps the other
nodes (junctions) and replaces each chain by one edge per direction of travel carrying the
chain's summed length and remembering its nodes; `chain_route` attaches a start and goal that
lie inside chains to the ends of their chain and runs scipy's Dijkstra on the small graph, then
expands the chains back into the full node list. Its lengths are those of Dijkstra over the
full graph (the same edges, summed in another order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, dijkstra

DIRECT = -1
"""`ChainGraph.edge_chain` of a contracted edge that is an edge of the full graph."""


@dataclass(frozen=True)
class ChainGraph:
    """A directed graph contracted to its junctions.

    `matrix` is [m + 1, m + 1] over the m junctions and one spare row (a start inside a chain);
    `edge_chain[e]` says what matrix entry e stands for: `DIRECT`, 2c (chain c from its head to
    its tail) or 2c + 1 (tail to head). Chain c's nodes are `flat[ptr[c]:ptr[c + 1]]` from head
    to tail; `fwd[i]` is the length of the edge into `flat[i]` from the node before it (the
    head for the first), `bwd[i]` of the edge back (inf on one-way chains); `tail_fwd`,
    `tail_bwd` are the last node's edges to and from the tail."""

    matrix: csr_matrix
    edge_chain: NDArray[np.int64]
    junction: NDArray[np.int64]
    junction_of: NDArray[np.int64]
    chain_of: NDArray[np.int64]
    place: NDArray[np.int64]
    flat: NDArray[np.int64]
    fwd: NDArray[np.float64]
    bwd: NDArray[np.float64]
    ptr: NDArray[np.int64]
    head: NDArray[np.int64]
    tail: NDArray[np.int64]
    tail_fwd: NDArray[np.float64]
    tail_bwd: NDArray[np.float64]
    total: float
    """Sum of the full graph's edge lengths: no shortest path is longer."""


@dataclass(frozen=True)
class _Nodes:
    """Per node of the full graph: first and last out-neighbour and in-neighbour with their
    edge lengths, and whether it is inside a chain (two-way or one-way)."""

    out: tuple[NDArray[np.int32], NDArray[np.int32]]
    out_w: tuple[NDArray[np.float64], NDArray[np.float64]]
    into: tuple[NDArray[np.int32], NDArray[np.int32]]
    into_w: tuple[NDArray[np.float64], NDArray[np.float64]]
    two_way: NDArray[np.bool_]
    one_way: NDArray[np.bool_]


def _canonical(matrix: csr_matrix) -> tuple[csr_matrix, NDArray[np.int32]]:
    """Canonical CSR (sorted, duplicates summed) without self-loops (no shortest path uses
    one) and the row of each entry; the input is not changed."""
    m = csr_matrix(matrix, dtype=np.float64)
    if not m.has_canonical_format:
        m = m.copy()
        m.sum_duplicates()
    n = m.shape[0]
    rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(m.indptr))
    keep = rows != m.indices
    if keep.all():
        return m, rows
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows[keep], minlength=n))])
    return csr_matrix((m.data[keep], m.indices[keep], indptr), shape=m.shape), rows[keep]


def _gather(values: NDArray[Any], at: NDArray[np.int64], has: NDArray[np.bool_], fill: float) -> NDArray[Any]:
    """`values[at]` where `has`, else `fill` (also for an empty `values`)."""
    if not len(values):
        return np.full(len(at), fill, dtype=values.dtype)
    return np.where(has, values[np.minimum(at, len(values) - 1)], fill)


def _nodes(m: csr_matrix, rows: NDArray[np.int32], forced: NDArray[np.bool_], symmetric: bool) -> _Nodes:
    """Neighbours of every node and the chain interiors: two distinct neighbours, either both
    ways to each (two-way) or in from one and out to the other (one-way); `forced` stay
    junctions. A `symmetric` matrix's in-neighbours are its out-neighbours."""
    n = m.shape[0]
    out_deg = np.diff(m.indptr).astype(np.int32)
    cols = m.indices
    has = out_deg > 0
    out = (_gather(cols, m.indptr[:-1], has, -1), _gather(cols, m.indptr[1:] - 1, has, -1))
    out_w = (_gather(m.data, m.indptr[:-1], has, np.inf), _gather(m.data, m.indptr[1:] - 1, has, np.inf))
    if symmetric:
        two_way = (out_deg == 2) & ~forced
        return _Nodes(out, out_w, out, out_w, two_way, np.zeros(n, bool))
    in_deg = np.bincount(cols, minlength=n)
    in0, in1 = np.full(n, n, np.int32), np.full(n, -1, np.int32)
    np.minimum.at(in0, cols, rows)
    np.maximum.at(in1, cols, rows)
    w0, w1 = np.full(n, np.inf), np.full(n, np.inf)
    at0, at1 = rows == in0[cols], rows == in1[cols]
    w0[cols[at0]], w1[cols[at1]] = m.data[at0], m.data[at1]
    two_way = (out_deg == 2) & (in_deg == 2) & (out[0] == in0) & (out[1] == in1) & ~forced
    one_way = (out_deg == 1) & (in_deg == 1) & (out[0] != in0) & ~forced
    return _Nodes(out, out_w, (in0, in1), (w0, w1), two_way, one_way)


def _ends(nodes: _Nodes) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """Each chain node's two neighbours, the one a one-way chain comes in from first."""
    a = np.where(nodes.one_way, nodes.into[0], nodes.out[0])
    b = np.where(nodes.one_way, nodes.out[0], nodes.out[1])
    return a, b


def _inner_graph(nodes: _Nodes, ones: NDArray[np.float64]
                 ) -> tuple[NDArray[np.int64], csr_matrix, NDArray[np.bool_]]:
    """The chain nodes, the CSR of the edges between them (their local indices; `ones`, at
    least twice as many as the nodes, lends its data) and which of them may start their chain
    (next to a junction, upstream on a one-way chain)."""
    inner = np.flatnonzero(nodes.two_way | nodes.one_way)
    k = len(inner)
    local = np.full(len(nodes.two_way) + 1, -1, np.int32)
    local[inner] = np.arange(k, dtype=np.int32)
    a, b = _ends(nodes)
    pair = np.empty(2 * k, np.int32)
    pair[0::2], pair[1::2] = local[a[inner]], local[b[inner]]
    linked = pair >= 0
    indptr = np.zeros(k + 1, np.int64)
    np.cumsum(linked[0::2].astype(np.int64) + linked[1::2], out=indptr[1:])
    graph = csr_matrix((ones[:int(indptr[-1])], pair[linked], indptr), shape=(k, k))
    upstream = ~linked[0::2] | (~linked[1::2] & nodes.two_way[inner])
    return inner, graph, upstream


def _chains(m: csr_matrix, rows: NDArray[np.int32], symmetric: bool) -> tuple[_Nodes, NDArray[np.int64], NDArray[np.int64],
                                                               NDArray[np.int64]]:
    """The chain nodes, each chain's nodes in order from one end (the upstream end of a
    one-way chain) and where each chain starts: (nodes, flat, ptr, label of each chain node).
    A cycle of chain nodes with no junction gets its lowest node made a junction."""
    forced = np.zeros(m.shape[0], bool)
    ones = np.ones(3 * m.shape[0])
    while True:
        nodes = _nodes(m, rows, forced, symmetric)
        inner, graph, upstream = _inner_graph(nodes, ones)
        k = len(inner)
        count, label = connected_components(graph, directed=True, connection="strong")
        start = np.full(count, k, np.int64)
        np.minimum.at(start, label[upstream], np.flatnonzero(upstream))
        if (start < k).all():
            break
        loose = np.full(count, k, np.int64)
        np.minimum.at(loose, label, np.arange(k))
        forced[inner[loose[start == k]]] = True
    seeded = csr_matrix((ones[:graph.nnz + count], np.concatenate([graph.indices, start]),
                         np.concatenate([graph.indptr, [graph.nnz + count]])), shape=(k + 1, k + 1))
    order = breadth_first_order(seeded, k, directed=True, return_predecessors=False)[1:]
    order = order[np.argsort(label[order], kind="stable")]
    ptr = np.concatenate([[0], np.cumsum(np.bincount(label, minlength=count))]).astype(np.int64)
    return nodes, inner[order], ptr, label[order]


def _chain_weights(nodes: _Nodes, flat: NDArray[np.int64], ptr: NDArray[np.int64]
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64],
                              NDArray[np.float64], NDArray[np.float64]]:
    """Head and tail junction of each chain and the lengths along it (`ChainGraph`'s fields)."""
    a, b = _ends(nodes)
    firsts, lasts = flat[ptr[:-1]], flat[ptr[1:] - 1]
    single = ptr[1:] - ptr[:-1] == 1
    second = np.where(single, -1, flat[np.minimum(ptr[:-1] + 1, len(flat) - 1)])
    head = np.where(a[firsts] != second, a[firsts], b[firsts])
    before_last = np.where(single, head, flat[np.maximum(ptr[1:] - 2, 0)])
    tail = np.where(b[lasts] != before_last, b[lasts], a[lasts])
    prev = np.empty_like(flat)
    prev[1:] = flat[:-1]
    prev[ptr[:-1]] = head
    fwd = np.where(nodes.into[0][flat] == prev, nodes.into_w[0][flat], nodes.into_w[1][flat])
    bwd = np.where(nodes.out[0][flat] == prev, nodes.out_w[0][flat], nodes.out_w[1][flat])
    bwd[nodes.one_way[flat]] = np.inf
    tail_fwd = np.where(nodes.out[0][lasts] == tail, nodes.out_w[0][lasts], nodes.out_w[1][lasts])
    tail_bwd = np.where(nodes.into[0][lasts] == tail, nodes.into_w[0][lasts], nodes.into_w[1][lasts])
    tail_bwd[nodes.one_way[lasts]] = np.inf
    return head, tail, fwd, bwd, tail_fwd, tail_bwd


def _junction_matrix(m: csr_matrix, rows: NDArray[np.int32], junction_of: NDArray[np.int64], count: int,
                     chain_edges: tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64],
                                        NDArray[np.int64]]) -> tuple[csr_matrix, NDArray[np.int64]]:
    """[count + 1]^2 CSR of the junction-to-junction edges and the chains' edges, the shortest
    kept where several join the same two junctions (self-loops dropped), and each entry's tag."""
    u, v = junction_of[rows], junction_of[m.indices]
    direct = (u >= 0) & (v >= 0)
    cu, cv, cw, ctag = chain_edges
    keep = (cu != cv) & np.isfinite(cw)
    u = np.concatenate([u[direct], cu[keep]])
    v = np.concatenate([v[direct], cv[keep]])
    w = np.concatenate([m.data[direct], cw[keep]])
    tag = np.concatenate([np.full(int(direct.sum()), DIRECT, np.int64), ctag[keep]])
    key = u * (count + 1) + v
    order = np.lexsort((w, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    order = order[first]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(u[order], minlength=count + 1))])
    matrix = csr_matrix((w[order], v[order].astype(np.int32), indptr.astype(np.int32)),
                        shape=(count + 1, count + 1))
    return matrix, tag[order]


def contract(matrix: csr_matrix, symmetric: bool = False) -> ChainGraph:
    """The chain graph of directed sparse graph `matrix` (positive edge lengths); `symmetric`
    (each edge's length the same both ways, as the route adjacency's) skips the in-neighbours."""
    m, rows = _canonical(matrix)
    n = m.shape[0]
    nodes, flat, ptr, label = _chains(m, rows, symmetric)
    head, tail, fwd, bwd, tail_fwd, tail_bwd = _chain_weights(nodes, flat, ptr)
    chain_of = np.full(n, -1, np.int64)
    chain_of[flat] = label
    place = np.full(n, -1, np.int64)
    place[flat] = np.arange(len(flat))
    junction = np.flatnonzero(chain_of < 0)
    junction_of = np.full(n, -1, np.int64)
    junction_of[junction] = np.arange(len(junction))
    fwd_total = _segment_sums(fwd, ptr) + tail_fwd
    bwd_total = _segment_sums(bwd, ptr) + tail_bwd
    chains = np.arange(len(head), dtype=np.int64)
    hj, tj = junction_of[head], junction_of[tail]
    edges = (np.concatenate([hj, tj]), np.concatenate([tj, hj]), np.concatenate([fwd_total, bwd_total]),
             np.concatenate([2 * chains, 2 * chains + 1]))
    small, tag = _junction_matrix(m, rows, junction_of, len(junction), edges)
    return ChainGraph(small, tag, junction, junction_of, chain_of, place, flat, fwd, bwd, ptr, head,
                      tail, tail_fwd, tail_bwd, float(m.data.sum()))


def _segment_sums(values: NDArray[np.float64], ptr: NDArray[np.int64]) -> NDArray[np.float64]:
    if len(ptr) <= 1:
        return np.zeros(0)
    return np.add.reduceat(values, ptr[:-1]) if len(values) else np.zeros(len(ptr) - 1)


@dataclass(frozen=True)
class _Leg:
    """A way between a node inside a chain and a junction (or to the other node on its chain):
    its length, the junction (contracted index, -1 for none) and the full nodes passed."""

    length: float
    junction: int
    nodes: NDArray[np.int64]


def _legs_out(g: ChainGraph, node: int) -> list[_Leg]:
    """From `node` (inside chain c) along its chain to the tail and back to the head."""
    c, i = int(g.chain_of[node]), int(g.place[node])
    p0, p1 = int(g.ptr[c]), int(g.ptr[c + 1])
    ahead = _Leg(float(g.fwd[i + 1:p1].sum() + g.tail_fwd[c]), int(g.junction_of[g.tail[c]]),
                 np.concatenate([g.flat[i:p1], [g.tail[c]]]))
    back = _Leg(float(g.bwd[p0:i + 1].sum()), int(g.junction_of[g.head[c]]),
                np.concatenate([g.flat[p0:i + 1][::-1], [g.head[c]]]))
    return [leg for leg in (ahead, back) if np.isfinite(leg.length)]


def _legs_in(g: ChainGraph, node: int) -> list[_Leg]:
    """Into `node` (inside chain c) from its chain's head and from its tail."""
    c, i = int(g.chain_of[node]), int(g.place[node])
    p0, p1 = int(g.ptr[c]), int(g.ptr[c + 1])
    ahead = _Leg(float(g.fwd[p0:i + 1].sum()), int(g.junction_of[g.head[c]]),
                 np.concatenate([[g.head[c]], g.flat[p0:i + 1]]))
    back = _Leg(float(g.bwd[i + 1:p1].sum() + g.tail_bwd[c]), int(g.junction_of[g.tail[c]]),
                np.concatenate([[g.tail[c]], g.flat[i:p1][::-1]]))
    return [leg for leg in (ahead, back) if np.isfinite(leg.length)]


def _along(g: ChainGraph, start: int, goal: int) -> list[_Leg]:
    """The way from `start` to `goal` inside their common chain, if they share one."""
    if g.chain_of[start] < 0 or g.chain_of[start] != g.chain_of[goal]:
        return []
    i, j = int(g.place[start]), int(g.place[goal])
    if i < j:
        return [_Leg(float(g.fwd[i + 1:j + 1].sum()), -1, g.flat[i:j + 1])]
    leg = _Leg(float(g.bwd[j + 1:i + 1].sum()), -1, g.flat[j:i + 1][::-1])
    return [leg] if np.isfinite(leg.length) else []


def _with_start(g: ChainGraph, legs: list[_Leg]) -> csr_matrix:
    """`g.matrix` with its spare row holding the start's legs (the shorter where both reach
    one junction)."""
    best: dict[int, float] = {}
    for leg in legs:
        best[leg.junction] = min(best.get(leg.junction, np.inf), leg.length)
    cols = np.array(sorted(best), np.int32)
    indptr = g.matrix.indptr.copy()
    indptr[-1] += len(cols)
    return csr_matrix((np.concatenate([g.matrix.data, [best[c] for c in cols]]),
                       np.concatenate([g.matrix.indices, cols]), indptr), shape=g.matrix.shape)


def _expand(g: ChainGraph, path: list[int]) -> list[NDArray[np.int64]]:
    """The full nodes after the first of contracted path `path` (junction indices)."""
    out = []
    for u, v in zip(path[:-1], path[1:]):
        row = slice(g.matrix.indptr[u], g.matrix.indptr[u + 1])
        e = int(g.matrix.indptr[u] + np.searchsorted(g.matrix.indices[row], v))
        tag = int(g.edge_chain[e])
        if tag >= 0:
            c = tag // 2
            inner = g.flat[g.ptr[c]:g.ptr[c + 1]]
            out.append(inner if tag % 2 == 0 else inner[::-1])
        out.append(g.junction[[v]])
    return out


def _goal_way(g: ChainGraph, dist: NDArray[np.float64], start: int, goal: int
              ) -> tuple[float, int, NDArray[np.int64]]:
    """The shortest way to `goal` given the contracted distances `dist`: (length, junction it
    leaves the contracted graph at or -1 inside the start's chain, the full nodes after it)."""
    if g.chain_of[goal] < 0:
        j = int(g.junction_of[goal])
        ways = [(float(dist[j]), j, np.zeros(0, np.int64))]
    else:
        ways = [(float(dist[leg.junction]) + leg.length, leg.junction, leg.nodes[1:])
                for leg in _legs_in(g, goal)]
    ways += [(leg.length, -1, leg.nodes) for leg in _along(g, start, goal)]
    return min(ways, key=lambda w: w[0], default=(np.inf, -1, np.zeros(0, np.int64)))


def chain_route(g: ChainGraph, start: int, goal: int, limit: float = np.inf) -> tuple[float, list[int]]:
    """(length, nodes) of a shortest path from node `start` to node `goal` of the full graph
    found within `limit` metres; (inf, []) when there is none that short."""
    if start == goal:
        return 0.0, [start]
    outer = len(g.junction)
    starts = [] if g.chain_of[start] < 0 else _legs_out(g, start)
    source = outer if starts or g.chain_of[start] >= 0 else int(g.junction_of[start])
    matrix = _with_start(g, starts) if source == outer else g.matrix
    dist, pred = dijkstra(matrix, directed=True, indices=source, return_predecessors=True, limit=limit)
    length, end, tail = _goal_way(g, dist, start, goal)
    if not (np.isfinite(length) and length <= limit):
        return np.inf, []
    if end < 0:
        return length, tail.tolist()
    path = [end]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    if source == outer:
        leg = min((leg for leg in starts if leg.junction == path[1]), key=lambda leg: leg.length)
        head, path = [leg.nodes], path[1:]
    else:
        head = [np.array([start], np.int64)]
    return length, np.concatenate(head + _expand(g, path) + [tail]).astype(np.int64).tolist()
