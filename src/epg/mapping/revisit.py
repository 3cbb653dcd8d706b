"""Places that stay current: a later session of a map's place (in the map's frame: align it
first) updates the map (docs/design.md section 26).

- A session node in a cell the map holds is a revisit. When its localization embedding differs
  from the stored view (cosine below `change_rule`'s threshold for how far its pose is from
  the node's, measured on unchanged revisits: the map's held-out frames against the node of
  their own cell), the place changed and the node takes the new view (pose, embeddings,
  frame); otherwise the node is confirmed.
- A session node in a cell the map lacks is a new node.
- Each node records `first_seen`, `last_seen` and `confirmations`, and `changed` (the stamp of
  the last change, CHANGED_NEVER when none) in `extra/life/*` (docs/format.md). Stamps are the
  caller's (seconds, e.g. Unix time of the session); a map without a record was built at 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.errors import EpgError
from epg.geometry.grid import Grid, GridConfig
from epg.geometry.poses import pose_errors
from epg.graph.epg import HELD_OUT_EMBEDDING, HELD_OUT_POSE, EmbeddingPoseGraph
from epg.mapping.merge import check_compatible, merge_maps
from epg.mapping.sampler import one_per_cell
from epg.mapping.seen_changes import NodeChange, change_floor, seen_changes

LIFE_PREFIX = "life/"
FIRST_SEEN = LIFE_PREFIX + "first_seen"
LAST_SEEN = LIFE_PREFIX + "last_seen"
CONFIRMATIONS = LIFE_PREFIX + "confirmations"
CHANGED = LIFE_PREFIX + "changed"
CHANGED_NEVER = -1.0
REVISITS_KEY = "revisits"
"""`build` key: one record per session applied (stamp, threshold, counts)."""
CHANGE_QUANTILE = 0.02
"""Share of the map's unchanged revisits (held-out frames against their cell's node) that the
change rule may call changed."""
CHANGE_NOISE = 0.005
"""Cosine an unchanged view may lose at the very same pose (fp16 storage, encoder jitter)."""
MIN_REVISIT_SAMPLES = 5
DEFAULT_CHANGE_COSINE = 0.5
"""Used (and said so) when the map has too few held-out frames in node cells to measure one."""


@dataclass(frozen=True)
class ChangeRule:
    """When a revisit's view counts as changed: its cosine to the stored view is below
    `same_pose - per_cell * offset`, where offset is how far the revisit's pose is from the
    node's, in cells (metres / dl + degrees / dtheta). An unchanged view loses similarity as the
    pose moves, so the same cosine means a change at the same pose and nothing a cell away."""

    same_pose: float
    per_cell: float
    source: str

    def thresholds(self, offsets: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.same_pose - self.per_cell * np.asarray(offsets, dtype=np.float64)

    def changed(self, grid: GridConfig, stored: NDArray[np.float32], seen: NDArray[np.float32],
                stored_poses: NDArray[np.float64], seen_poses: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether each revisit's view (`seen` [n, d] localization vectors, taken at
        `seen_poses`) changed from the stored one (`stored`, at `stored_poses`)."""
        offsets = pose_offsets(grid, seen_poses, stored_poses)
        return np.asarray(np.sum(stored * seen, axis=1) < self.thresholds(offsets), bool)


def pose_offsets(grid: GridConfig, a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """How far poses `a` [n, 4, 4] are from poses `b`, in cells (metres / dl + degrees / dtheta)."""
    dxyz, dang = pose_errors(a, b)
    return np.asarray(dxyz / grid.dl + dang / grid.dtheta_deg, dtype=np.float64)


@dataclass
class RevisitReport:
    """What a session did to the map. Counted on the result: `revisited` = `len(changed)` +
    `confirmed` distinct map cells, and the updated map has `added` more nodes than the map
    (`epg changes --since STAMP` lists the changed and the added ones)."""

    stamp: float
    threshold: float
    """Cosine below which a revisit at the node's very pose counts as changed."""
    threshold_per_cell: float
    """How much lower the threshold lies per cell of pose offset (`ChangeRule`)."""
    threshold_source: str
    revisited: int
    changed: list[int]
    """Node ids (in the updated map) whose view was replaced."""
    confirmed: int
    added: int
    session_nodes: int = 0
    """Nodes the session brought."""
    shared_cells: int = 0
    """Session nodes that fell in a cell with a later session node (a session moved into the
    map's frame can put two in one cell): only the latest of a cell is applied."""
    seen_changed: list[int] = field(default_factory=list)
    """Node ids (in the updated map) the session's depth saw changed from another viewpoint
    (`seen_changes`): marked changed, their stored view kept (the session has none from there)."""
    seen_unchanged: int = 0
    """Map nodes outside the revisited cells the session's depth saw unchanged (confirmed)."""
    undetermined: dict[str, int] = field(default_factory=dict)
    """Map nodes outside the revisited cells nothing could judge, counted by why."""
    change_floor: str = ""
    """Where the depth's changed share came from (`ChangeFloor.source`), "" when not used."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def node_life(graph: EmbeddingPoseGraph) -> dict[str, NDArray[Any]]:
    """The map's node records (first_seen, last_seen, confirmations, changed), as arrays of the
    caller's own (a loaded map's extras are read-only views of its file); a map without them
    was seen once, at 0 (its build)."""
    n = len(graph)
    life: dict[str, NDArray[Any]] = {FIRST_SEEN: np.zeros(n), LAST_SEEN: np.zeros(n),
                                     CONFIRMATIONS: np.zeros(n, np.int32), CHANGED: np.full(n, CHANGED_NEVER)}
    for name in life:
        stored = graph.extras.get(name)
        if stored is not None and len(stored) == n:
            life[name] = np.array(stored, dtype=life[name].dtype)
    return life


def change_rule(graph: EmbeddingPoseGraph) -> ChangeRule:
    """The map's change rule, measured on its unchanged revisits (its held-out frames against
    the node of the cell each falls in): `CHANGE_NOISE` below 1 at the same pose, and a slope
    that leaves all but `CHANGE_QUANTILE` of those revisits above the line."""
    held, poses = graph.extras.get(HELD_OUT_EMBEDDING), graph.extras.get(HELD_OUT_POSE)
    vectors = np.asarray(graph.embedding("localization"), np.float32)
    if held is not None and poses is not None and len(held) and held.shape[1] == vectors.shape[1]:
        node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
        poses = np.asarray(poses, np.float64)
        keys = Grid(graph.grid).pose_keys(poses)
        pairs = [(h, node_of[tuple(k)]) for h, k in enumerate(keys.tolist()) if tuple(k) in node_of]
        if len(pairs) >= MIN_REVISIT_SAMPLES:
            rows, nodes = np.array(pairs).T
            cosines = np.sum(np.asarray(held, np.float32)[rows] * vectors[nodes], axis=1)
            offsets = pose_offsets(graph.grid, poses[rows], graph.poses[nodes])
            apart = offsets > 1e-6
            if apart.sum() >= MIN_REVISIT_SAMPLES:
                lost = np.maximum(1.0 - CHANGE_NOISE - cosines[apart], 0.0) / offsets[apart]
                slope = float(np.quantile(lost, 1.0 - CHANGE_QUANTILE))
                return ChangeRule(1.0 - CHANGE_NOISE, slope,
                                  f"measured on {len(pairs)} held-out frames against their cell's node")
    return ChangeRule(DEFAULT_CHANGE_COSINE, 0.0,
                      "default (the map has too few held-out frames in node cells)")


def update_map(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, stamp: float,
               threshold: float | None = None, depth: bool = True
               ) -> tuple[EmbeddingPoseGraph, RevisitReport]:
    """The map after a later `session` (same grid and encoders, in the map's frame) at `stamp`:
    changed places take the session's view, unchanged ones are confirmed, new cells are added.
    Of session nodes that share a cell of the map's grid, the latest is applied. With `depth`
    (and depth in both maps' sources), every map node the session looks at from anywhere is
    judged by `seen_changes`: that judgement decides a revisit (else the change rule does), and
    a node outside the revisited cells is marked changed, or confirmed, or left undetermined."""
    check_compatible(graph, session)
    if "localization" not in graph.encoders:
        raise EpgError("tracking changes needs localization embeddings")
    life = node_life(graph)
    if len(graph) and stamp < float(life[LAST_SEEN].max()):
        raise EpgError(f"stamp {stamp} is before the map's last update ({life[LAST_SEEN].max()})")
    rule = ChangeRule(threshold, 0.0, "given") if threshold is not None else change_rule(graph)
    session_keys = Grid(graph.grid).pose_keys(session.poses)
    latest = one_per_cell(session_keys, session.timestamps) if len(session) else np.zeros(0, np.int64)
    applied = session.subset(latest)
    node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
    revisits = [(j, node_of[tuple(k)]) for j, k in enumerate(session_keys[latest].tolist())
                if tuple(k) in node_of]
    seen, floor = _seen(graph, session, depth)
    is_changed = _by_depth(seen, revisits, _changed(graph, applied, revisits, rule))
    replaced = {i for (_, i), c in zip(revisits, is_changed) if c}
    confirmed = [i for (_, i), c in zip(revisits, is_changed) if not c]
    revisited_rows = {j for j, _ in revisits}
    take = sorted({j for (j, _), c in zip(revisits, is_changed) if c}
                  | (set(range(len(applied))) - revisited_rows))
    updated = merge_maps(graph, applied.subset(np.asarray(take, np.int64)), policy="latest")
    life[CONFIRMATIONS][confirmed] += 1
    life[LAST_SEEN][[i for _, i in revisits]] = stamp
    revisited_nodes = {n for _, n in revisits}
    elsewhere = [seen[i] for i in sorted(seen) if i not in revisited_nodes]
    _mark_seen(life, elsewhere, stamp)
    records, changed_ids = _life_after(graph, updated, life, replaced, stamp)
    updated.extras.update(records)
    seen_ids = _ids_after(graph, updated, [c.node for c in elsewhere if c.state == "changed"])
    report = RevisitReport(float(stamp), float(rule.same_pose), rule.per_cell, rule.source, len(revisits),
                           changed_ids, len(confirmed), len(updated) - len(graph), len(session),
                           len(session) - len(applied), seen_ids,
                           sum(c.state == "unchanged" for c in elsewhere), _reasons(elsewhere), floor)
    record = report.to_dict() | {"changed": len(changed_ids), "seen_changed": len(seen_ids)}
    updated.build[REVISITS_KEY] = [*graph.build.get(REVISITS_KEY, []), record]
    return updated, report


def _seen(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, depth: bool
          ) -> tuple[dict[int, NodeChange], str]:
    """`seen_changes` of every map node by node id ({} without `depth`), and the floor's source."""
    if not depth or not len(graph) or not len(session):
        return {}, ""
    floor = change_floor(graph)
    return {c.node: c for c in seen_changes(graph, session, floor=floor)}, floor.source


def _by_depth(seen: dict[int, NodeChange], revisits: list[tuple[int, int]], by_views: NDArray[np.bool_]
              ) -> NDArray[np.bool_]:
    """Whether each revisit changed: the depth's judgement of its node where it has one, else
    the change rule's (`by_views`)."""
    judged = [seen.get(i) for _, i in revisits]
    return np.array([c.state == "changed" if c is not None and c.state != "undetermined" else bool(v)
                     for c, v in zip(judged, by_views)], bool)


def _ids_after(graph: EmbeddingPoseGraph, updated: EmbeddingPoseGraph, nodes: list[int]) -> list[int]:
    """The ids in `updated` of map nodes `nodes` it kept (matched by sequence and frame)."""
    new_of = {(int(s), int(f)): i for i, (s, f) in enumerate(zip(updated.sequence, updated.frame_index))}
    keys = [(int(graph.sequence[n]), int(graph.frame_index[n])) for n in nodes]
    return sorted(new_of[k] for k in keys if k in new_of)


def _mark_seen(life: dict[str, NDArray[Any]], judged: list[NodeChange], stamp: float) -> None:
    """Map nodes the session's depth judged from elsewhere: changed ones stamped changed,
    unchanged ones confirmed; both seen at `stamp`."""
    changed = [c.node for c in judged if c.state == "changed"]
    unchanged = [c.node for c in judged if c.state == "unchanged"]
    life[CHANGED][changed] = stamp
    life[CONFIRMATIONS][unchanged] += 1
    life[LAST_SEEN][changed + unchanged] = stamp


def _reasons(judged: list[NodeChange]) -> dict[str, int]:
    """How many undetermined nodes for each reason."""
    out: dict[str, int] = {}
    for c in judged:
        if c.state == "undetermined":
            key = c.reason.split(" (")[0]
            out[key] = out.get(key, 0) + 1
    return out


def _life_after(graph: EmbeddingPoseGraph, updated: EmbeddingPoseGraph, life: dict[str, NDArray[Any]],
                replaced: set[int], stamp: float) -> tuple[dict[str, NDArray[Any]], list[int]]:
    """The updated map's node records (the map's nodes keep theirs in `life`; a session node
    that replaced map node `i in replaced` keeps its first sighting and confirmations and is
    changed at `stamp`; any other session node is new at `stamp`) and the changed node ids."""
    from_session = np.asarray(updated.sequence) >= len(graph.sequences)
    old_of = {(int(s), int(f)): i for i, (s, f) in enumerate(zip(graph.sequence, graph.frame_index))}
    node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
    records = {name: np.empty(len(updated), values.dtype) for name, values in life.items()}
    changed_ids = []
    for node in range(len(updated)):
        if not from_session[node]:
            old = old_of[(int(updated.sequence[node]), int(updated.frame_index[node]))]
            for name in records:
                records[name][node] = life[name][old]
            continue
        old = node_of.get(tuple(updated.keys[node].tolist()), -1)
        was_there = old >= 0 and old in replaced
        records[FIRST_SEEN][node] = life[FIRST_SEEN][old] if was_there else stamp
        records[LAST_SEEN][node] = stamp
        records[CONFIRMATIONS][node] = life[CONFIRMATIONS][old] if was_there else 0
        records[CHANGED][node] = stamp if was_there else CHANGED_NEVER
        if was_there:
            changed_ids.append(node)
    return records, changed_ids


def _changed(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, revisits: list[tuple[int, int]],
             rule: ChangeRule) -> NDArray[np.bool_]:
    """Whether each revisit (session row, map node) saw its place changed under `rule`."""
    if not revisits:
        return np.zeros(0, bool)
    rows, nodes = (np.asarray(v, np.int64) for v in zip(*revisits))
    return rule.changed(graph.grid, np.asarray(graph.embedding("localization"), np.float32)[nodes],
                        np.asarray(session.embedding("localization"), np.float32)[rows],
                        graph.poses[nodes], session.poses[rows])


def changes_since(graph: EmbeddingPoseGraph, since: float) -> list[dict[str, Any]]:
    """Nodes whose view changed, or that appeared, at or after `since` (oldest first)."""
    life = node_life(graph)
    changed = life[CHANGED] >= since
    new = (life[FIRST_SEEN] >= since) & (life[FIRST_SEEN] > 0) & ~changed
    rows = np.flatnonzero(changed | new)
    when = np.where(changed[rows], life[CHANGED][rows], life[FIRST_SEEN][rows])
    rows = rows[np.argsort(when, kind="stable")]
    return [{"node": int(i), "change": "changed" if changed[i] else "new",
             "stamp": float(life[CHANGED][i] if changed[i] else life[FIRST_SEEN][i]),
             "position": graph.positions[i].tolist(), "first_seen": float(life[FIRST_SEEN][i]),
             "last_seen": float(life[LAST_SEEN][i]), "confirmations": int(life[CONFIRMATIONS][i]),
             "frame": graph.frame_paths[i]} for i in rows.tolist()]
