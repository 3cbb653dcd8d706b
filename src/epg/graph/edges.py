"""Edges of the node graph: where a robot can go from one stored pose to another.

- traversal: consecutive nodes of a sequence in time order; the camera really moved between
  them, and the edge length is the trajectory's arc length between the two frames;
- spatial: nodes whose position cells touch (Chebyshev distance <= 1 in (i, j, k)) and whose
  viewing directions differ by at most `max_angle_deg`; length = straight-line distance.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from epg.graph.epg import EDGE_SPATIAL, EDGE_TRAVERSAL


def traversal_edges(sequence: NDArray[np.integer], order_key: NDArray[np.floating],
                    arc_length: NDArray[np.floating]) -> tuple[NDArray[np.int32], NDArray[np.float32]]:
    """Edges between nodes consecutive in `order_key` within the same sequence.

    `arc_length[n]` is the distance travelled along the trajectory from the start of the
    node's sequence to the node's frame.
    """
    order = np.lexsort((order_key, sequence))
    a, b = order[:-1], order[1:]
    same = sequence[a] == sequence[b]
    a, b = a[same], b[same]
    lengths = np.abs(arc_length[b] - arc_length[a]).astype(np.float32)
    return np.sort(np.stack([a, b], axis=1), axis=1).astype(np.int32), lengths


def spatial_edges(keys: NDArray[np.integer], positions: NDArray[np.floating],
                  directions: NDArray[np.floating], max_angle_deg: float,
                  ) -> tuple[NDArray[np.int32], NDArray[np.float32]]:
    """Edges between nodes in touching position cells with close viewing directions."""
    if keys.shape[0] < 2:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    tree = cKDTree(np.asarray(keys[:, :3], dtype=np.float64))
    pairs = tree.query_pairs(r=1.0, p=np.inf, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    cos = np.einsum("ij,ij->i", directions[pairs[:, 0]], directions[pairs[:, 1]])
    pairs = pairs[cos >= np.cos(np.radians(max_angle_deg)) - 1e-9]
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    lengths = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    return pairs.astype(np.int32), lengths.astype(np.float32)


def build_edges(sequence: NDArray[np.integer], order_key: NDArray[np.floating],
                arc_length: NDArray[np.floating], keys: NDArray[np.integer],
                positions: NDArray[np.floating], directions: NDArray[np.floating],
                max_angle_deg: float) -> tuple[NDArray[np.int32], NDArray[np.uint8], NDArray[np.float32]]:
    """All edges, deduplicated (a traversal edge wins over a spatial one on the same pair)."""
    t_idx, t_len = traversal_edges(sequence, order_key, arc_length)
    s_idx, s_len = spatial_edges(keys, positions, directions, max_angle_deg)
    idx = np.concatenate([t_idx, s_idx]).reshape(-1, 2)
    kind = np.concatenate([np.full(len(t_idx), EDGE_TRAVERSAL, np.uint8),
                           np.full(len(s_idx), EDGE_SPATIAL, np.uint8)])
    length = np.concatenate([t_len, s_len])
    if idx.shape[0] == 0:
        return idx.astype(np.int32), kind, length
    _, first = np.unique(idx, axis=0, return_index=True)
    first = np.sort(first)
    return idx[first].astype(np.int32), kind[first], length[first].astype(np.float32)
