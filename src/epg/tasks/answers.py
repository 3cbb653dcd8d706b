"""The answer of each task as JSON-ready data, of the types declared in `epg.tasks.schema`
(docs/design.md section 13).

`epg query/ask/navigate/info --json` print what these functions return (`epg locate` prints
`epg.tasks.locate.Location.to_json()`), and `epg serve` sends the same dictionaries, checked
against the same declarations, so a client can switch between the CLI and the HTTP API without
changing a line.
"""

from __future__ import annotations

import base64
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import NDArray

from epg import checks
from epg.errors import ConfigError
from epg.geometry.poses import horizontal_basis
from epg.graph.epg import EDGE_KINDS, EmbeddingPoseGraph
from epg.io.pages import gather_rows, scan_chunks
from epg.tasks.floorplan import FloorPlan
from epg.tasks.profile import PROFILE_KEY, map_profile
from epg.tasks.query import MapSearch, QueryHit, TextAnswer
from epg.tasks.schema import (
    AskAnswer,
    ChangesAnswer,
    EdgeEntry,
    FloorPlanAnswer,
    MapInfo,
    NavigateAnswer,
    NodesAnswer,
    QueryAnswer,
)
from epg.tasks.verdict import Verdict, judge, map_thresholds, stored_thresholds

if TYPE_CHECKING:  # only annotations: `epg query` need not import the route planner and scipy
    from epg.tasks.disambiguate import Disambiguation
    from epg.tasks.navigate import Navigation


def query_answer(query: str, kind: str, modality: str, hits: Sequence[QueryHit]) -> QueryAnswer:
    """`epg query --json`: the query (text, or the image's name), its kind and the ranked hits."""
    return {"query": query, "kind": kind, "modality": modality, "results": [h.to_json() for h in hits]}


def image_query_answer(graph: EmbeddingPoseGraph, query: str, modality: str,
                       hits: Sequence[QueryHit]) -> QueryAnswer:
    """`epg query --image --json`: `query_answer` plus, for localization embeddings, the map's
    verdict on the best match (is this a place the map has seen?), the rule `epg locate` uses."""
    out = query_answer(query, "image", modality, hits)
    if modality == "localization" and hits:
        out.update(cast(QueryAnswer, image_verdict(graph, hits[0].score).to_json()))
        out = cast(QueryAnswer, {k: v for k, v in out.items() if v is not None})
    return out


def image_verdict(graph: EmbeddingPoseGraph, top_cosine: float) -> Verdict:
    """The map's verdict on an image whose best localization match scored `top_cosine`."""
    return judge(map_thresholds(graph), "simple", top_cosine)


def text_query_answer(answer: TextAnswer) -> QueryAnswer:
    """`epg query TEXT --json`: `query_answer` plus whether the map holds it (`found`)."""
    out = query_answer(answer.query, "text", "semantic", answer.hits)
    out.update(cast(QueryAnswer, answer.found_json()))
    return out


def ask_answer(result: Disambiguation, sentence: str) -> AskAnswer:
    """`epg ask --json`: the extracted phrase, whether it is ambiguous and the groups."""
    return cast(AskAnswer, result.to_json() | {"sentence": sentence})


def navigate_answer(nav: Navigation) -> NavigateAnswer:
    """`epg navigate --json`: the goal node, the waypoints and the route's length."""
    return cast(NavigateAnswer, nav.to_json())


def map_answer(graph: EmbeddingPoseGraph, path: str | Path, file_bytes: int | None = None) -> MapInfo:
    """`epg info --json`: what a map holds, how it was built, its sizes and its file (`file_bytes`:
    the size of the file it was read from; default: the file's size now), its re-localization
    profile and its stored known/unknown verdict (None: calibrated when asked)."""
    stored = stored_thresholds(graph)
    profile_source = "stored" if PROFILE_KEY in graph.build else "resolved (the map stores none)"
    size = Path(path).stat().st_size if file_bytes is None else file_bytes
    return cast(MapInfo, graph.summary() | {
        "file": str(path), "file_bytes": size,
        "reloc_profile": map_profile(graph).to_dict() | {"source": profile_source},
        "verdict": None if stored is None else stored.summary()})


NODES_ANSWER_MAX = 20_000
"""Most nodes one `nodes_answer` lists (about 6 MB of JSON): a 10 M-node map's whole list would
be tens of GB of Python objects, enough to stop a server; beyond it, an even sample."""
_PLAN_CHUNK = 1 << 20
"""Nodes projected on the plan at a time when a box is asked for (no [N, 2] temporaries)."""


def nodes_answer(search: MapSearch, box: Sequence[float] | None = None,
                 limit: int = NODES_ANSWER_MAX) -> NodesAnswer:
    """The nodes as `epg info --nodes` lists them, plus their top-down `plan` coordinates and
    viewing direction on the map's horizontal plane (metres), and the edges between them: for
    drawing. `box` (x0, y0, x1, y1 on the plan): only the nodes that lie in it. Where more than
    `limit` qualify, every `stride`-th of them in node order (`sampled`, no edges): the whole
    shape of a city-scale map in one answer, its detail by boxes."""
    graph = search.graph
    limit = checks.count("limit", limit, maximum=NODES_ANSWER_MAX)
    e1, e2 = horizontal_basis(graph.grid.up)
    basis = np.stack([e1, e2], axis=1)
    chosen = np.arange(len(graph)) if box is None else _nodes_in_box(graph, basis, _plan_box(box))
    total, stride = len(chosen), max(1, -(-len(chosen) // limit))
    chosen = chosen[::stride]
    poses = graph.node_poses(chosen)
    plan = poses.position @ basis
    direction = np.asarray(poses.rotation[:, :, 2], np.float64) @ basis
    nodes = [entry | {"plan": [float(plan[i, 0]), float(plan[i, 1])],
                      "plan_direction": [float(direction[i, 0]), float(direction[i, 1])]}
             for i, entry in enumerate(graph.node_list(chosen, poses))]
    edges = [] if stride > 1 else _edges_among(graph, chosen, whole=box is None)
    return cast(NodesAnswer, {"nodes": nodes, "edges": edges, "up": list(graph.grid.up), "total": total,
                              "stride": stride, "sampled": stride > 1})


def _plan_box(box: Sequence[float]) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1), finite, x0 <= x1 and y0 <= y1."""
    x0, y0, x1, y1 = checks.finite_vector("box", box, 4)
    if x0 > x1 or y0 > y1:
        raise ConfigError(f"the box ({x0:g}, {y0:g}) - ({x1:g}, {y1:g}) is empty: "
                          "it needs x0 <= x1 and y0 <= y1")
    return x0, y0, x1, y1


def _nodes_in_box(graph: EmbeddingPoseGraph, basis: NDArray[np.float64],
                  box: tuple[float, float, float, float]) -> NDArray[np.int64]:
    """The nodes whose plan coordinates lie in `box`, in node order."""
    x0, y0, x1, y1 = box
    found = []
    # enumerate, not a zip with a range: a zip that stops on the range skips the last release
    for i, rows in enumerate(scan_chunks(graph.positions, _PLAN_CHUNK)):
        plan = np.asarray(rows) @ basis
        inside = (plan[:, 0] >= x0) & (plan[:, 0] <= x1) & (plan[:, 1] >= y0) & (plan[:, 1] <= y1)
        found.append(np.flatnonzero(inside) + i * _PLAN_CHUNK)
    return np.concatenate(found) if found else np.zeros(0, np.int64)


def _edges_among(graph: EmbeddingPoseGraph, nodes: NDArray[np.int64], whole: bool) -> list[EdgeEntry]:
    """The edges with both ends among `nodes` (`whole`: all of them)."""
    pairs, kinds, lengths = graph.edges, graph.edge_kind, graph.edge_length
    if not whole:
        member = np.zeros(len(graph), bool)
        member[nodes] = True
        both = [member[rows[:, 0]] & member[rows[:, 1]] for rows in scan_chunks(pairs, _PLAN_CHUNK)]
        kept = np.flatnonzero(np.concatenate([*both, np.zeros(0, bool)]))
        pairs, kinds, lengths = (gather_rows(a, kept) for a in (pairs, kinds, lengths))
    return [{"a": int(a), "b": int(b), "kind": EDGE_KINDS.get(int(k), str(k)), "length_m": float(length)}
            for (a, b), k, length in zip(pairs.tolist(), kinds.tolist(), lengths.tolist())]


def floor_plan_answer(plan: FloorPlan | None) -> FloorPlanAnswer:
    """The map's scene cloud seen from above (`epg.tasks.floorplan`) as a PNG data URI and
    where it lies on the plan (metres); `available` false for a map without a cloud."""
    if plan is None:
        return {"available": False, "x0": 0.0, "y0": 0.0, "cell": 0.0, "width": 0, "height": 0,
                "points": 0, "image": ""}
    return {"available": True, "x0": plan.origin[0], "y0": plan.origin[1], "cell": plan.cell,
            "width": plan.shape[1], "height": plan.shape[0], "points": plan.points,
            "image": "data:image/png;base64," + base64.b64encode(plan.png).decode("ascii")}


def changes_answer(graph: EmbeddingPoseGraph, since: float) -> ChangesAnswer:
    """`epg changes MAP --since STAMP --json`: the nodes whose view changed, or that appeared, at
    or after `since` (`epg.mapping.revisit`), a stamp in `checks.STAMP_RANGE_S` (a negative one
    would name every node, each "changed" before any session)."""
    from epg.mapping.revisit import changes_since

    since = checks.stamp("since", since)
    changes = changes_since(graph, since)
    return cast(ChangesAnswer, {"since": float(since), "count": len(changes), "changes": changes})
