"""`epg loops MAP --out MAP2 [--report loops.json]`: close the map's loops from its own
embeddings. Each node's nearest earlier nodes in the localization space that lie far back
along the trajectory are checked by ICP of their depth views (and against how far the
odometry can have drifted); the accepted loops and the odometry are solved as a pose graph
(GTSAM) and the optimised poses re-pose the map as `epg correct` does. The report lists every
candidate, accepted or rejected with the reason, its evidence and the pose change it caused."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from epg.cli.args import add_flags, add_output, add_quiet, existing_path, output_path, settings_from_args
from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output, write_text_atomic
from epg.mapping.correct import reachable_sources
from epg.tasks.loops import NO_LOOPS, LoopReport, close_loops
from epg.tasks.settings import LoopSettings


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The flags of `epg loops`: the map, the outputs and every `LoopSettings` field's flag."""
    p = sub.add_parser("loops", help="close the map's loops (pose-graph optimisation)", description=__doc__)
    p.add_argument("map", type=existing_path, metavar="MAP.epg")
    add_output(p, "OUT.epg", also_out=True)
    p.add_argument("--report", type=output_path, default=None, metavar="LOOPS.json",
                   help="write every candidate loop with its evidence here")
    add_flags(p, LoopSettings)
    add_quiet(p)
    return p


def summary(report: LoopReport) -> str:
    """The one-line outcome of a loop closure."""
    if not report.accepted:
        return f"{NO_LOOPS} ({report.candidates} candidates checked, none verified)"
    return (f"{report.accepted} of {report.candidates} candidate loops closed; nodes moved up to "
            f"{report.max_moved_m:.3f} m (mean {report.mean_moved_m:.3f} m); {report.nodes_after} nodes "
            f"(was {report.nodes_before})")


def run(args: argparse.Namespace) -> int:
    check_output(args.output, [args.map], what="map")
    graph = load_map(args.map, verify=True)
    sources = reachable_sources(graph)
    if sources is None and not args.quiet:
        print("the map's dataset is not at hand: loops are verified with stored depth where there is "
              "some, and the nodes move with their frames", file=sys.stderr)
    closed, report = close_loops(graph, sources, settings_from_args(LoopSettings, args))
    save_map(closed, args.output)
    if args.report is not None:
        write_text_atomic(args.report, json.dumps(report.to_dict(), indent=1) + "\n")
    print(f"wrote {args.output}: {summary(report)}", file=sys.stderr)
    return 0
