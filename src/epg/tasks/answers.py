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

from epg import checks
from epg.geometry.poses import horizontal_basis
from epg.graph.epg import EDGE_KINDS, EmbeddingPoseGraph
from epg.tasks.floorplan import FloorPlan
from epg.tasks.profile import PROFILE_KEY, map_profile
from epg.tasks.query import MapSearch, QueryHit, TextAnswer
from epg.tasks.schema import (
    AskAnswer,
    ChangesAnswer,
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


def nodes_answer(search: MapSearch) -> NodesAnswer:
    """Every node as `epg info --nodes` lists it, plus its top-down `plan` coordinates and
    viewing direction on the map's horizontal plane (metres), and every edge: for drawing."""
    graph = search.graph
    e1, e2 = horizontal_basis(graph.grid.up)
    basis = np.stack([e1, e2], axis=1)
    plan, direction = graph.positions @ basis, graph.directions @ basis
    nodes = [entry | {"plan": [float(plan[i, 0]), float(plan[i, 1])],
                      "plan_direction": [float(direction[i, 0]), float(direction[i, 1])]}
             for i, entry in enumerate(graph.node_list())]
    edges = [{"a": int(a), "b": int(b), "kind": EDGE_KINDS.get(int(k), str(k)), "length_m": float(length)}
             for (a, b), k, length in zip(graph.edges.tolist(), graph.edge_kind.tolist(),
                                          graph.edge_length.tolist())]
    return cast(NodesAnswer, {"nodes": nodes, "edges": edges, "up": list(graph.grid.up)})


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
