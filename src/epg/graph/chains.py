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

import itertools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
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

    `matrix` is [m + 1, m + 1] over the m junctions (`junction`: their nodes) and one spare
    row (a start inside a chain); `edge_chain[e]` says what matrix entry e stands for: `DIRECT`,
    2c (chain c from its head to its tail) or 2c + 1 (tail to head). `slot[v]` is node v's
    junction index, or -1 - i for `flat[i]`. Chain c's nodes are `flat[ptr[c]:ptr[c + 1]]` from
    head to tail; `fwd[i]` is the length of the edge into `flat[i]` from the node before it
    (the head for the first), `bwd[i]` of the edge back (inf on one-way chains); `tail_fwd`,
    `tail_bwd` are the last node's edges to and from the tail; `labels[j]` is junction j's
    connected component (edge directions ignored), numbered from 0."""

    matrix: csr_matrix
    edge_chain: NDArray[np.int64]
    junction: NDArray[np.int64]
    slot: NDArray[np.integer[Any]]
    flat: NDArray[np.integer[Any]]
    fwd: NDArray[np.float64]
    bwd: NDArray[np.float64]
    ptr: NDArray[np.int64]
    head: NDArray[np.int64]
    tail: NDArray[np.int64]
    tail_fwd: NDArray[np.float64]
    tail_bwd: NDArray[np.float64]
    total: float
    """Sum of the full graph's edge lengths: no shortest path is longer."""
    labels: NDArray[np.int32]
    scratch: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)
    """What routes keep between calls (`_StartRow`)."""

    @property
    def component_count(self) -> int:
        """Connected components of the full graph."""
        return int(self.labels.max()) + 1 if len(self.labels) else 0

    def component(self, node: int) -> int:
        """Node `node`'s connected component (a chain node is in its chain head's)."""
        slot = int(self.slot[node])
        if slot < 0:
            slot = int(self.slot[self.head[self.place(node)[0]]])
        return int(self.labels[slot])

    def place(self, node: int) -> tuple[int, int]:
        """(chain, index in `flat`) of a node inside a chain; (-1, -1) for a junction."""
        slot = int(self.slot[node])
        if slot >= 0:
            return -1, -1
        i = -1 - slot
        return int(np.searchsorted(self.ptr, self.ptr.dtype.type(i), side="right")) - 1, i


@dataclass(frozen=True)
class _Inner:
    """The chain nodes `node` [k], their neighbours `a` and `b` (a before b on a one-way chain)
    and the edge lengths `a_in` (a to the node), `a_out` (back), `b_in`, `b_out` (inf where
    there is no such edge)."""

    node: NDArray[np.int64]
    a: NDArray[np.integer[Any]]
    b: NDArray[np.integer[Any]]
    a_in: NDArray[np.float64]
    a_out: NDArray[np.float64]
    b_in: NDArray[np.float64]
    b_out: NDArray[np.float64]
    two_way: NDArray[np.bool_]


def _canonical(matrix: csr_matrix) -> csr_matrix:
    """Canonical CSR (sorted, duplicates summed) without self-loops (no shortest path uses
    one); the input is not changed."""
    m = csr_matrix(matrix, dtype=np.float64)
    if not m.has_canonical_format:
        m = m.copy()
        m.sum_duplicates()
    if m.diagonal().any():
        m = m.copy()
        m.setdiag(0.0)
        m.eliminate_zeros()
    return m


def _inner_symmetric(m: csr_matrix, forced: NDArray[np.bool_]) -> _Inner:
    """Chain nodes of a symmetric matrix: two neighbours (the edges both ways, one length)."""
    node = np.flatnonzero((np.diff(m.indptr) == 2) & ~forced)
    e = m.indptr[node]
    wa, wb = m.data[e], m.data[e + 1]
    return _Inner(node, m.indices[e], m.indices[e + 1], wa, wa, wb, wb, np.ones(len(node), bool))


def _inner_directed(m: csr_matrix, forced: NDArray[np.bool_]) -> _Inner:
    """Chain nodes: two distinct neighbours, either both ways to each (two-way) or in from one
    and out to the other (one-way)."""
    n = m.shape[0]
    out_deg = np.diff(m.indptr)
    in_deg = np.bincount(m.indices, minlength=n)
    cand = (((out_deg == 2) & (in_deg == 2)) | ((out_deg == 1) & (in_deg == 1))) & ~forced
    node = np.flatnonzero(cand)
    k = len(node)
    local = np.full(n, -1, np.int64)
    local[node] = np.arange(k)
    sel = cand[m.indices]
    c, r, w = local[m.indices[sel]], np.repeat(np.arange(n), out_deg)[sel], m.data[sel]
    in0, in1 = np.full(k, n, np.int64), np.full(k, -1, np.int64)
    np.minimum.at(in0, c, r)
    np.maximum.at(in1, c, r)
    w0, w1 = np.full(k, np.inf), np.full(k, np.inf)
    at0, at1 = r == in0[c], r == in1[c]
    w0[c[at0]], w1[c[at1]] = w[at0], w[at1]
    e = m.indptr[node]
    two = out_deg[node] == 2
    o0, o1, ow0, ow1 = m.indices[e], m.indices[e + two], m.data[e], m.data[e + two]
    one_way = ~two & (o0 != in0)
    keep = (two & (o0 == in0) & (o1 == in1)) | one_way
    inner = _Inner(node, np.where(one_way, in0, o0), np.where(one_way, o0, o1), w0,
                   np.where(one_way, np.inf, ow0), np.where(one_way, np.inf, w1),
                   np.where(one_way, ow0, ow1), ~one_way)
    return _Inner(*(getattr(inner, f.name)[keep] for f in fields(inner)))


def _inner_graph(inner: _Inner, n: int) -> tuple[csr_matrix, NDArray[np.bool_]]:
    """The CSR of the edges between chain nodes (their indices in `inner`) and which of them
    may start their chain (next to a junction, upstream on a one-way chain)."""
    k = len(inner.node)
    local = np.full(n, -1, np.int32)
    local[inner.node] = np.arange(k, dtype=np.int32)
    pair = np.empty(2 * k, np.int32)
    pair[0::2], pair[1::2] = local[inner.a], local[inner.b]
    linked = pair >= 0
    indptr = np.zeros(k + 1, np.int32)
    np.cumsum(linked[0::2].astype(np.int32) + linked[1::2], out=indptr[1:])
    ones = np.broadcast_to(np.float64(1.0), (int(indptr[-1]),))
    upstream = ~linked[0::2] | (~linked[1::2] & inner.two_way)
    return csr_matrix((ones, pair[linked], indptr), shape=(k, k)), upstream


def _chains(m: csr_matrix, symmetric: bool) -> tuple[_Inner, NDArray[np.int32], NDArray[np.int64]]:
    """The chain nodes, their order (indices in the first) chain by chain from one end (the
    upstream end of a one-way chain), and where each chain starts in that order. A cycle of
    chain nodes with no junction gets its lowest node made a junction."""
    forced = np.zeros(m.shape[0], bool)
    while True:
        inner = (_inner_symmetric if symmetric else _inner_directed)(m, forced)
        graph, upstream = _inner_graph(inner, m.shape[0])
        k = len(inner.node)
        count, label = connected_components(graph, directed=True, connection="strong")
        start = np.full(count, k, np.int64)
        np.minimum.at(start, label[upstream], np.flatnonzero(upstream))
        if (start < k).all():
            break
        loose = np.full(count, k, np.int64)
        np.minimum.at(loose, label, np.arange(k))
        forced[inner.node[loose[start == k]]] = True
    seeded = csr_matrix((np.broadcast_to(np.float64(1.0), (graph.nnz + count,)),
                         np.concatenate([graph.indices, start.astype(np.int32)]),
                         np.concatenate([graph.indptr, [graph.nnz + count]]).astype(np.int32)),
                        shape=(k + 1, k + 1))
    order = breadth_first_order(seeded, k, directed=True, return_predecessors=False)[1:]
    order = order[np.argsort(label[order], kind="stable")]
    ptr = np.zeros(count + 1, np.int64)
    np.cumsum(np.bincount(label, minlength=count), out=ptr[1:])
    return inner, order, ptr


def _chain_weights(inner: _Inner, order: NDArray[np.int32], ptr: NDArray[np.int64], symmetric: bool
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.float64],
                              NDArray[np.float64], NDArray[np.float64]]:
    """Head and tail junction of each chain and the lengths along it (`ChainGraph`'s fields;
    a symmetric graph's `bwd` is its `fwd`)."""
    nodes, a, b = inner.node[order], inner.a[order], inner.b[order]
    starts, ends = ptr[:-1], ptr[1:] - 1
    single = ends == starts
    second = np.where(single, -1, nodes[np.minimum(starts + 1, max(len(nodes) - 1, 0))])
    head = np.where(a[starts] != second, a[starts], b[starts]).astype(np.int64)
    before_last = np.where(single, head, nodes[np.maximum(ends - 1, 0)])
    tail = np.where(b[ends] != before_last, b[ends], a[ends]).astype(np.int64)
    prev = np.empty_like(nodes)
    prev[1:] = nodes[:-1]
    prev[starts] = head
    from_a = a == prev
    del nodes, prev
    fwd = inner.b_in[order]
    fwd[from_a] = inner.a_in[order[from_a]]
    bwd = fwd
    if not symmetric:
        bwd = inner.b_out[order]
        bwd[from_a] = inner.a_out[order[from_a]]
    last, to_b = order[ends], b[ends] == tail
    tail_fwd = np.where(to_b, inner.b_out[last], inner.a_out[last])
    tail_bwd = np.where(to_b, inner.b_in[last], inner.a_in[last])
    return head, tail, fwd, bwd, tail_fwd, tail_bwd


def _junction_matrix(m: csr_matrix, junction: NDArray[np.int64],
                     chain_edges: tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64],
                                        NDArray[np.int64]]) -> tuple[csr_matrix, NDArray[np.int64]]:
    """[m + 1]^2 CSR of the junction-to-junction edges and the chains' edges, the shortest
    kept where several join the same two junctions (self-loops dropped), and each entry's tag."""
    count = len(junction)
    direct = m[junction][:, junction]
    cu, cv, cw, ctag = chain_edges
    keep = (cu != cv) & np.isfinite(cw)
    u = np.concatenate([np.repeat(np.arange(count, dtype=np.int64), np.diff(direct.indptr)), cu[keep]])
    v = np.concatenate([direct.indices, cv[keep]])
    w = np.concatenate([direct.data, cw[keep]])
    tag = np.concatenate([np.full(direct.nnz, DIRECT, np.int64), ctag[keep]])
    key = u * (count + 1) + v
    order = np.lexsort((w, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    order = order[first]
    indptr = np.zeros(count + 2, np.int64)
    np.cumsum(np.bincount(u[order], minlength=count + 1), out=indptr[1:])
    matrix = csr_matrix((w[order], v[order].astype(np.int32), indptr.astype(np.int32)),
                        shape=(count + 1, count + 1))
    return matrix, tag[order]


def contract(matrix: csr_matrix, symmetric: bool = False) -> ChainGraph:
    """The chain graph of directed sparse graph `matrix` (positive edge lengths); `symmetric`
    (each edge's length the same both ways, as the route adjacency's) skips the in-neighbours."""
    m = _canonical(matrix)
    n = m.shape[0]
    inner, order, ptr = _chains(m, symmetric)
    head, tail, fwd, bwd, tail_fwd, tail_bwd = _chain_weights(inner, order, ptr, symmetric)
    flat = inner.node[order].astype(_index_dtype(n))
    del inner, order
    is_junction = np.ones(n, bool)
    is_junction[flat] = False
    junction = np.flatnonzero(is_junction)
    slot = node_slots(junction, flat, n)
    fwd_total = _segment_sums(fwd, ptr) + tail_fwd
    bwd_total = _segment_sums(bwd, ptr) + tail_bwd
    chains = np.arange(len(head), dtype=np.int64)
    hj, tj = slot[head].astype(np.int64), slot[tail].astype(np.int64)
    edges = (np.concatenate([hj, tj]), np.concatenate([tj, hj]), np.concatenate([fwd_total, bwd_total]),
             np.concatenate([2 * chains, 2 * chains + 1]))
    small, tag = _junction_matrix(m, junction, edges)
    return ChainGraph(small, tag, junction, slot, flat, fwd, bwd, ptr, head, tail, tail_fwd, tail_bwd,
                      float(m.data.sum()), junction_components(small))


def _index_dtype(count: int) -> type[np.signedinteger[Any]]:
    """int32 for indices below `count` while it fits, else int64."""
    return np.int32 if count < np.iinfo(np.int32).max else np.int64


def node_slots(junction: NDArray[np.integer[Any]], flat: NDArray[np.integer[Any]], nodes: int
               ) -> NDArray[np.integer[Any]]:
    """`ChainGraph.slot` of junctions and chain nodes (indices in range): each node's junction
    index, or -1 - i for `flat[i]`; a node that is neither keeps the largest value of the dtype."""
    index = _index_dtype(nodes)
    slot = np.full(nodes, np.iinfo(index).max, index)
    slot[junction] = np.arange(len(junction), dtype=index)
    slot[flat] = np.arange(-1, -1 - len(flat), -1, dtype=index)
    return slot


def junction_components(matrix: csr_matrix) -> NDArray[np.int32]:
    """`ChainGraph.labels` of a contracted `matrix` (its spare row left out): the junctions'
    connected components, edge directions ignored (a chain joins its two ends)."""
    count, labels = connected_components(matrix, directed=False)
    labels = labels[:matrix.shape[0] - 1]
    if len(labels) and labels.max() >= count - 1:
        labels = np.unique(labels, return_inverse=True)[1]
    return np.asarray(labels, np.int32)


def node_components(g: ChainGraph) -> tuple[int, NDArray[np.int32]]:
    """Connected components of the full graph and each node's: its junction's, or its chain
    head's."""
    out = np.empty(len(g.slot), np.int32)
    out[g.junction] = g.labels
    out[g.flat] = np.repeat(g.labels[g.slot[g.head]], np.diff(g.ptr))
    return g.component_count, out


def _segment_sums(values: NDArray[np.float64], ptr: NDArray[np.int64]) -> NDArray[np.float64]:
    """Sum of each `values[ptr[c]:ptr[c + 1]]` (all non-empty)."""
    if len(ptr) <= 1:
        return np.zeros(0)
    return np.add.reduceat(values, ptr[:-1])


@dataclass(frozen=True)
class _Leg:
    """A way between a node inside a chain and a junction (or to the other node on its chain):
    its length, the junction (contracted index, -1 for none) and the full nodes passed."""

    length: float
    junction: int
    nodes: NDArray[np.integer[Any]]


def _legs_out(g: ChainGraph, node: int) -> list[_Leg]:
    """From `node` (inside chain c) along its chain to the tail and back to the head."""
    c, i = g.place(node)
    p0, p1 = int(g.ptr[c]), int(g.ptr[c + 1])
    ahead = _Leg(float(g.fwd[i + 1:p1].sum() + g.tail_fwd[c]), int(g.slot[g.tail[c]]),
                 np.concatenate([g.flat[i:p1], [g.tail[c]]]))
    back = _Leg(float(g.bwd[p0:i + 1].sum()), int(g.slot[g.head[c]]),
                np.concatenate([g.flat[p0:i + 1][::-1], [g.head[c]]]))
    return [leg for leg in (ahead, back) if np.isfinite(leg.length)]


def _legs_in(g: ChainGraph, node: int) -> list[_Leg]:
    """Into `node` (inside chain c) from its chain's head and from its tail."""
    c, i = g.place(node)
    p0, p1 = int(g.ptr[c]), int(g.ptr[c + 1])
    ahead = _Leg(float(g.fwd[p0:i + 1].sum()), int(g.slot[g.head[c]]),
                 np.concatenate([[g.head[c]], g.flat[p0:i + 1]]))
    back = _Leg(float(g.bwd[i + 1:p1].sum() + g.tail_bwd[c]), int(g.slot[g.tail[c]]),
                np.concatenate([[g.tail[c]], g.flat[i:p1][::-1]]))
    return [leg for leg in (ahead, back) if np.isfinite(leg.length)]


def _along(g: ChainGraph, start: int, goal: int) -> list[_Leg]:
    """The way from `start` to `goal` inside their common chain, if they share one."""
    (c, i), (d, j) = g.place(start), g.place(goal)
    if c < 0 or c != d:
        return []
    if i < j:
        return [_Leg(float(g.fwd[i + 1:j + 1].sum()), -1, g.flat[i:j + 1])]
    leg = _Leg(float(g.bwd[j + 1:i + 1].sum()), -1, g.flat[j:i + 1][::-1])
    return [leg] if np.isfinite(leg.length) else []


def _start_entries(legs: list[_Leg]) -> tuple[NDArray[np.int32], NDArray[np.float64]]:
    """The spare row's columns (ascending) and lengths for a start with `legs` (the shorter
    where both reach one junction)."""
    best: dict[int, float] = {}
    for leg in legs:
        best[leg.junction] = min(best.get(leg.junction, np.inf), leg.length)
    cols = sorted(best)
    return np.array(cols, np.int32), np.array([best[c] for c in cols], np.float64)


def _with_start(g: ChainGraph, legs: list[_Leg]) -> csr_matrix:
    """`g.matrix` with its spare row holding the start's legs, in new arrays."""
    cols, lengths = _start_entries(legs)
    indptr = g.matrix.indptr.copy()
    indptr[-1] += len(cols)
    return csr_matrix((np.concatenate([g.matrix.data, lengths]), np.concatenate([g.matrix.indices, cols]),
                       indptr), shape=g.matrix.shape)


class _StartRow:
    """A writable copy of a contracted matrix with room for a start's legs (at most two) in its
    spare row, used by one route at a time: a route from inside a chain then writes two entries
    instead of copying the matrix (40 MB at 10 M nodes, 3-15 ms a route, most of it page faults
    of the fresh allocation)."""

    def __init__(self, matrix: csr_matrix) -> None:
        nnz = matrix.nnz
        self.nnz, self.shape = nnz, matrix.shape
        self.data = np.empty(nnz + 2, np.float64)
        self.data[:nnz] = matrix.data
        self.indices = np.empty(nnz + 2, np.int32)
        self.indices[:nnz] = matrix.indices
        self.indptr = np.array(matrix.indptr, np.int32)
        self.lock = threading.Lock()

    @contextmanager
    def holding(self, legs: list[_Leg]) -> Iterator[csr_matrix | None]:
        """The matrix with the start's legs while no other route holds it, else None."""
        if not self.lock.acquire(blocking=False):
            yield None
            return
        try:
            cols, lengths = _start_entries(legs)
            end = self.nnz + len(cols)
            self.indices[self.nnz:end], self.data[self.nnz:end] = cols, lengths
            self.indptr[-1] = end
            yield csr_matrix((self.data[:end], self.indices[:end], self.indptr), shape=self.shape, copy=False)
        finally:
            self.indptr[-1] = self.nnz
            self.lock.release()


_START_ROWS_LOCK = threading.Lock()


def _start_row(g: ChainGraph) -> _StartRow:
    """`g`'s `_StartRow`, made on a first route from inside a chain."""
    with _START_ROWS_LOCK:
        row = g.scratch.get("start-row")
        if row is None:
            row = g.scratch["start-row"] = _StartRow(g.matrix)
        return row


def _expand(g: ChainGraph, path: list[int]) -> list[NDArray[np.integer[Any]]]:
    """The full nodes after the first of contracted path `path` (junction indices)."""
    out = []
    for u, v in itertools.pairwise(path):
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
              ) -> tuple[float, int, NDArray[np.integer[Any]]]:
    """The shortest way to `goal` given the contracted distances `dist`: (length, junction it
    leaves the contracted graph at or -1 inside the start's chain, the full nodes after it)."""
    ways: list[tuple[float, int, NDArray[np.integer[Any]]]] = []
    if g.slot[goal] >= 0:
        j = int(g.slot[goal])
        ways.append((float(dist[j]), j, np.zeros(0, np.int64)))
    else:
        ways += [(float(dist[leg.junction]) + leg.length, leg.junction, leg.nodes[1:])
                 for leg in _legs_in(g, goal)]
    ways += [(leg.length, -1, leg.nodes) for leg in _along(g, start, goal)]
    return min(ways, key=lambda w: w[0], default=(np.inf, -1, np.zeros(0, np.int64)))


def chain_route(g: ChainGraph, start: int, goal: int, limit: float = np.inf) -> tuple[float, list[int]]:
    """(length, nodes) of a shortest path from node `start` to node `goal` of the full graph
    found within `limit` metres; (inf, []) when there is none that short."""
    if start == goal:
        return 0.0, [start]
    outer = len(g.junction)
    inside = bool(g.slot[start] < 0)
    starts = _legs_out(g, start) if inside else []
    source = outer if inside else int(g.slot[start])
    search = {"directed": True, "indices": source, "return_predecessors": True, "limit": limit}
    if source == outer:
        with _start_row(g).holding(starts) as held:
            dist, pred = dijkstra(held if held is not None else _with_start(g, starts), **search)
    else:
        dist, pred = dijkstra(g.matrix, **search)
    length, end, tail = _goal_way(g, dist, start, goal)
    if not (np.isfinite(length) and length <= limit):
        return np.inf, []
    if end < 0:
        return length, tail.tolist()
    path = [end]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    head: list[NDArray[np.integer[Any]]] = [np.array([start], np.int64)]
    if source == outer:
        leg = min((leg for leg in starts if leg.junction == path[1]), key=lambda leg: leg.length)
        head, path = [leg.nodes], path[1:]
    return length, np.concatenate(head + _expand(g, path) + [tail]).astype(np.int64).tolist()


_INDEX_ARRAYS = ("edge_chain", "junction", "flat", "ptr", "head", "tail")
_LENGTH_ARRAYS = ("fwd", "bwd", "tail_fwd", "tail_bwd")


def chain_arrays(g: ChainGraph) -> dict[str, NDArray[Any]]:
    """`g` as plain numeric arrays (to store in a map file): the matrix as its CSR triple, `total`
    as one float, indices as int32 where the graph allows; `bwd` left out where it is `fwd` (a
    symmetric contraction's) and `slot` always (`chain_graph` rebuilds it from `junction` and
    `flat` while checking that they hold every node once, in less time than checking a stored
    one)."""
    index = _index_dtype(2 * len(g.slot))  # edge_chain's tags reach 2c + 1
    out: dict[str, NDArray[Any]] = {
        "matrix_data": np.asarray(g.matrix.data, np.float64),
        "matrix_indices": np.asarray(g.matrix.indices, np.int32),
        "matrix_indptr": np.asarray(g.matrix.indptr, np.int32),
        "total": np.array([g.total], np.float64)}
    out |= {name: np.asarray(getattr(g, name), index) for name in _INDEX_ARRAYS}
    out |= {name: np.asarray(getattr(g, name)) for name in _LENGTH_ARRAYS}
    out["labels"] = np.asarray(g.labels, np.int32)
    if g.bwd is g.fwd:
        del out["bwd"]
    return out


def chain_graph(arrays: dict[str, NDArray[Any]], nodes: int) -> ChainGraph:
    """The `ChainGraph` of `chain_arrays`' output for a graph of `nodes` nodes, the arrays used as
    given (memory-mapped stays memory-mapped). Maps stored before 2026-12-25 hold a `slot`
    array, not read (it is rebuilt), and no `labels` (computed). Shapes, dtypes and ranges are
    checked first, so arrays from a damaged or hostile file raise ValueError instead of crashing
    scipy or indexing out of range."""
    a = {name: array for name, array in arrays.items() if name != "slot"}
    if "bwd" not in a and "fwd" in a:
        a["bwd"] = a["fwd"]
    floats = ("matrix_data", "total", *_LENGTH_ARRAYS)
    names = ("matrix_indices", "matrix_indptr", *_INDEX_ARRAYS, *floats)
    missing = [n for n in names if a.get(n) is None]
    if missing:
        raise ValueError(f"lacks {', '.join(missing)}")
    for name in names:
        array, kind = a[name], "f" if name in floats else "i"
        if array.ndim != 1 or array.dtype.kind != kind:
            raise ValueError(f"{name} is {array.dtype} {array.shape}, expected a 1-d "
                             f"{'float' if kind == 'f' else 'integer'} array")
    _check_chain_sizes(a, nodes)
    slot = _check_chain_values(a, nodes)
    m = len(a["junction"])
    matrix = csr_matrix((a["matrix_data"], a["matrix_indices"], a["matrix_indptr"]), shape=(m + 1, m + 1))
    labels = a.get("labels")
    if labels is None:
        labels = junction_components(matrix)
    elif labels.ndim != 1 or labels.dtype.kind != "i" or len(labels) != m or not _within(labels, 0, m):
        raise ValueError(f"the junctions' components are {labels.dtype} {labels.shape}, expected "
                         f"{m} labels in [0, {m})")
    return ChainGraph(matrix, a["edge_chain"], a["junction"], slot, a["flat"], a["fwd"], a["bwd"],
                      a["ptr"], a["head"], a["tail"], a["tail_fwd"], a["tail_bwd"], float(a["total"][0]),
                      labels)


def _check_chain_sizes(a: dict[str, NDArray[Any]], nodes: int) -> None:
    """The arrays' lengths agree with each other and with `nodes`."""
    m, f, c = len(a["junction"]), len(a["flat"]), len(a["head"])
    nnz = len(a["matrix_data"])
    want = {"fwd": f, "bwd": f, "ptr": c + 1, "tail": c, "tail_fwd": c, "tail_bwd": c,
            "matrix_indices": nnz, "matrix_indptr": m + 2, "edge_chain": nnz, "total": 1}
    wrong = [f"{name} has {len(a[name])} entries, expected {size}"
             for name, size in want.items() if len(a[name]) != size]
    if m + f != nodes:
        wrong.append(f"{m} junctions and {f} chain nodes for {nodes} nodes")
    if wrong:
        raise ValueError("; ".join(wrong))


def _check_chain_values(a: dict[str, NDArray[Any]], nodes: int) -> NDArray[np.integer[Any]]:
    """Node and junction indices in range, the CSR canonical with an empty spare row, chains
    non-empty, every node a junction or on one chain, lengths not NaN and >= 0 (finite but
    where a one-way chain cannot be walked back); returns the node slots. One pass or two over
    each array, no temporaries of its size but the slots (a 10 M-node map's first route)."""
    m, f = len(a["junction"]), len(a["flat"])
    indptr, indices = a["matrix_indptr"], a["matrix_indices"]
    rows = _offsets(indptr, len(indices)) and indptr[-2] == indptr[-1]
    finite = ("matrix_data", "fwd", "total")
    walkable = ("tail_fwd", "tail_bwd") + (() if a["bwd"] is a["fwd"] else ("bwd",))
    checks = {
        "the matrix rows": rows,
        "the matrix columns": rows and _within(indices, 0, m) and _rows_ascending(indices, indptr),
        "the contracted edges' chains": _within(a["edge_chain"], DIRECT, 2 * len(a["head"])),
        "the junctions": _within(a["junction"], 0, nodes),
        "the chain nodes": _within(a["flat"], 0, nodes),
        "the chain ends": _within(a["head"], 0, nodes) and _within(a["tail"], 0, nodes),
        "the chain offsets": _offsets(a["ptr"], f) and bool((np.diff(a["ptr"]) > 0).all()),
        "the lengths": all(_within(a[n], 0.0, np.inf, finite=True) for n in finite)
        and all(_within(a[n], 0.0, np.inf) for n in walkable),
    }
    bad = [what for what, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{', '.join(bad)} out of range")
    slot = node_slots(a["junction"], a["flat"], nodes)
    covered = not nodes or int(slot.max()) < m
    if not (covered and (slot[a["head"]] >= 0).all() and (slot[a["tail"]] >= 0).all()):
        raise ValueError("the node slots out of range: the junctions and chain nodes do not hold "
                         "every node once, or a chain ends inside a chain")
    return slot


def _offsets(ptr: NDArray[Any], total: int) -> bool:
    """`ptr` runs from 0 to `total` without going back (CSR row or chain offsets)."""
    return bool(len(ptr) and ptr[0] == 0 and ptr[-1] == total and (np.diff(ptr) >= 0).all())


def _rows_ascending(indices: NDArray[Any], indptr: NDArray[Any]) -> bool:
    """Each CSR row's columns strictly ascending (canonical: sorted, no duplicates); `indptr`
    already checked as offsets."""
    row_start = np.zeros(len(indices) + 1, bool)
    row_start[indptr] = True
    return bool(((np.diff(indices) > 0) | row_start[1:-1]).all()) if len(indices) > 1 else True


def _within(values: NDArray[Any], low: float, high: float, finite: bool = False) -> bool:
    """Every value in [low, high) (integers) or [low, high] (floats, NaN never; `finite`: no inf)."""
    if not len(values):
        return True
    lowest, highest = values.min(), values.max()
    if values.dtype.kind == "f":
        return bool(lowest >= low and highest <= high and (not finite or highest < np.inf))
    return bool(lowest >= low and highest < high)
