"""`epg correct MAP TRAJECTORY -o OUT.epg`: apply SLAM's corrected trajectory (TUM `stamp tx ty
tz qx qy qz qw`, or a folder's poses.csv) to a map. When the map's dataset is where it was
built from, the grid is re-run on the corrected poses (only frames that become nodes now are
encoded); otherwise the nodes move with their frames and the map records that it is
approximate. Edges, the scene cloud and the known/unknown thresholds are rebuilt."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import add_output, count, existing_path, float_list
from epg.data.trajectory import read_trajectory
from epg.errors import EpgError
from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output
from epg.mapping.correct import check_covers, correct_map, drifting_trajectory, reachable_sources
from epg.tasks.verdict import calibrate_and_store


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("correct", help="apply a corrected (loop-closed) trajectory to a map",
                       description=__doc__)
    p.add_argument("map", type=existing_path, metavar="MAP.epg")
    p.add_argument("trajectory", type=existing_path, metavar="TRAJECTORY", nargs="?",
                   help="TUM or KITTI trajectory (stamp tx ty tz qx qy qz qw), or a poses.csv / its folder")
    p.add_argument("--drift", type=float_list((2, 3)), default=None, metavar="PCT,DEG_PER_M[,SCALE_PCT]",
                   help="instead of a trajectory: the map's dataset poses with seeded odometry drift "
                        "(a random walk of PCT %% of the distance and DEG_PER_M deg/m of yaw, e.g. 2,1, "
                        "and a systematic scale error of SCALE_PCT %%), to test loop closure")
    p.add_argument("--seed", type=count(0, 2**32 - 1), default=0, help="the drift's seed")
    add_output(p, "OUT.epg")
    p.add_argument("--no-source", action="store_true",
                   help="do not read the map's dataset: move the nodes only (approximate)")
    return p


def run(args: argparse.Namespace) -> int:
    if (args.trajectory is None) == (args.drift is None):
        raise EpgError("give a TRAJECTORY or --drift PCT,DEG_PER_M (one of them)")
    check_output(args.output, [args.map, *([args.trajectory] if args.trajectory else [])], what="map")
    graph = load_map(args.map, verify=True)
    sources = None if args.no_source else reachable_sources(graph)
    if args.drift is not None:
        if sources is None or len(sources) != 1:
            raise EpgError("--drift needs the map's dataset at hand (a map of one sequence)", args.map)
        pct, deg_per_m, *scale = args.drift
        trajectory = drifting_trajectory(sources[0], pct, deg_per_m, args.seed, scale[0] if scale else 0.0)
    else:
        trajectory = read_trajectory(args.trajectory)
    check_covers(trajectory, graph)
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
