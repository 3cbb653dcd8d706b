"""`epg correct MAP TRAJECTORY -o OUT.epg`: apply SLAM's corrected trajectory (TUM `stamp tx ty
tz qx qy qz qw`, or a folder's poses.csv) to a map. When the map's dataset is where it was
built from, the grid is re-run on the corrected poses (only frames that become nodes now are
encoded); otherwise the nodes move with their frames and the map records that it is
approximate. Edges, the scene cloud and the known/unknown thresholds are rebuilt."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import add_output, existing_path
from epg.data.detect import open_sequence
from epg.data.frame import PosedSequence
from epg.data.trajectory import read_trajectory
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output
from epg.mapping.correct import check_covers, correct_map
from epg.tasks.verdict import calibrate_and_store


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("correct", help="apply a corrected (loop-closed) trajectory to a map",
                       description=__doc__)
    p.add_argument("map", type=existing_path, metavar="MAP.epg")
    p.add_argument("trajectory", type=existing_path, metavar="TRAJECTORY",
                   help="TUM trajectory (stamp tx ty tz qx qy qz qw), or a poses.csv / its folder")
    add_output(p, "OUT.epg")
    p.add_argument("--no-source", action="store_true",
                   help="do not read the map's dataset: move the nodes only (approximate)")
    return p


def reachable_sources(graph: EmbeddingPoseGraph) -> list[PosedSequence] | None:
    """The map's datasets opened where it was built from, or None when one is not there (a
    live map's session keeps only its nodes' pixels: never a dataset)."""
    sources = []
    for description in graph.sequences:
        root = Path(str(description.get("root", "")))
        if not description.get("root") or not root.exists() or description.get("format") == "live":
            return None
        sources.append(open_sequence(root, str(description.get("format", "auto"))))
    return sources


def run(args: argparse.Namespace) -> int:
    check_output(args.output, [args.map, args.trajectory], what="map")
    graph = load_map(args.map, verify=True)
    trajectory = read_trajectory(args.trajectory)
    check_covers(trajectory, graph)
    sources = None if args.no_source else reachable_sources(graph)
    if sources is None:
        print("the map's dataset is not at hand: moving its nodes with their frames (approximate)",
              file=sys.stderr)
    corrected, report = correct_map(graph, trajectory, sources)
    calibrate_and_store(corrected)
    save_map(corrected, args.output)
    how = ("approximate: nodes moved, " + f"{report.merged_nodes} merged into shared cells"
           if report.approximate else f"re-encoded {report.reencoded_frames} frames, reused "
           f"{report.reused_frames}, {report.held_out_encoded} held-out frames")
    print(f"wrote {args.output}: {report.nodes_after} nodes (was {report.nodes_before}); {how}"
          + (f"; {report.not_covered} not covered by the trajectory" if report.not_covered else ""),
          file=sys.stderr)
    return 0
