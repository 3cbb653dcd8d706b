"""`epg info MAP`: what a map holds, how it was built and how big it is."""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

from epg.cli.args import add_json, print_json
from epg.flags import changed_flags
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.routes import route_graph_state
from epg.graph.storage import load_map
from epg.io.text import printable
from epg.tasks.answers import map_answer
from epg.tasks.schema import NodeListEntry


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="describe a map", description=__doc__)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    add_json(p, "the summary")
    p.add_argument("--nodes", action="store_true",
                   help="also list every node: position, yaw, pitch, timestamp, sequence, frame")
    return p


ROUTE_GRAPH_LINES = {
    "stored": "stored (the first route reads it instead of contracting the edges)",
    "stale": "stored for other edges: not used ('epg index MAP' stores it again)",
}


def _mb(n: int) -> str:
    return f"{n / 1e6:.3f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def settings_line(build_record: dict[str, Any]) -> str | None:
    """How the map was built, as the `epg build` flags that differ from the defaults (its saved
    `BuildSettings`); None for a map that records none (merged, live, or older maps)."""
    from epg.mapping.settings import SETTINGS_KEY, BuildSettings  # light: no build stack

    record = build_record.get(SETTINGS_KEY)
    if not isinstance(record, dict):
        return None
    flags = changed_flags(BuildSettings, record)
    return printable(f"  built with       {' '.join(flags) if flags else 'the defaults'}")


def extras_lines(graph: EmbeddingPoseGraph, info: Mapping[str, Any]) -> list[str]:
    """The extras' size and shapes and, where one is stored, whether the route graph is used."""
    lines = [f"  extras           {_mb(info['extras_bytes'])}  {info['extras']}"] if info["extras"] else []
    routes = route_graph_state(graph)
    if routes in ROUTE_GRAPH_LINES:
        lines.append(f"  route graph      {ROUTE_GRAPH_LINES[routes]}")
    return lines


def run(args: argparse.Namespace) -> int:
    graph = load_map(args.map)
    info = map_answer(graph, args.map)
    if args.nodes:
        info["node_list"] = cast(list[NodeListEntry], graph.node_list())
    if args.json:
        print_json(info)
        return 0
    grid = info["grid"]
    print(printable(f"{args.map}  ({info['software']}, {_mb(info['file_bytes'])})"))
    print(f"  nodes            {info['nodes']}  (from {info['frames_seen']} frames; "
          f"{info['frames_encoded']} encoded = {info['encoded_fraction']:.1%})")
    print(f"  grid             dl {grid['dl']} m, dtheta {grid['dtheta_deg']} deg, "
          f"dphi {grid['dphi_deg']} deg, up {grid['up']}")
    built = settings_line(info["build"])
    if built is not None:
        print(built)
    for modality, enc in info["encoders"].items():
        print(printable(f"  {modality:<16} {enc['name']} ({enc['dim']}-d)"))
    if not info["encoders"]:
        print("  encoders         none (poses only)")
    edges = ", ".join(f"{c} {k}" for k, c in info["edges"].items()) or "none"
    print(f"  edges            {edges}")
    print(f"  node table       {_mb(info['node_table_bytes'])}")
    print(f"  model state      {_mb(info['model_state_bytes'])}")
    for line in extras_lines(graph, info):
        print(printable(line))
    profile = info["reloc_profile"]
    print(f"  re-localization  sigma {profile['sigma_xyz']:g} m / {profile['sigma_ang_deg']:g} deg, "
          f"{profile['weighting']} weights, {profile['candidates']} candidates, bundles of "
          f"{profile['bundle_frames']} (stride {profile['stride']}), {profile['estimate']} estimate, "
          f"index {profile['index_kind']} [{profile['source']}]")
    verdict = info["verdict"]
    if verdict is None:
        print("  verdict          not stored (calibrated when first asked)")
    else:
        shown = ", ".join(f"{k} {'undetermined' if verdict[k] is None else format(verdict[k], '.3f')}"
                          for k in ("simple", "bundle"))
        if verdict.get("appearance") is not None:
            shown += f", bundle appearance {verdict['appearance']:.3f}"
        samples = ", ".join(f"{v} {k}" for k, v in verdict["samples"].items())
        when = verdict["calibrated"] or "undated"
        print(f"  verdict          {shown} (from {verdict['source']}: {samples}; {when})")
        for statistic, why in verdict["undetermined"].items():
            print(printable(f"                   {statistic} undetermined: {why}"))
    for s in info["sequences"]:
        span = s.get("time_span_s") or [None, None]
        when = f", {span[0]:.3f} .. {span[1]:.3f} s" if span[0] is not None else ""
        print(printable(f"  sequence         {s['name']} [{s['format']}] {s['root']} offset {s['offset']}, "
                        f"frames {s['frames']}{when}"))
    if args.nodes:
        print(f"{'node':>6} {'x':>9} {'y':>9} {'z':>9} {'yaw':>7} {'pitch':>6} {'time':>16}  "
              "sequence  frame")
        for n in info["node_list"]:
            x, y, z = n["position"]
            print(f"{n['node']:>6} {x:>9.3f} {y:>9.3f} {z:>9.3f} {n['yaw_deg']:>7.1f} "
                  f"{n['pitch_deg']:>6.1f} {n['timestamp']:>16.6f}  {n['sequence']}  {printable(n['frame'])}")
    return 0
