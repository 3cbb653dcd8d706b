"""`epg navigate MAP "TEXT" --from X,Y,Z[,YAW]`: a visited goal pose and waypoints along the graph.

Exit status: 0 a route was planned; 1 the goal is not connected to the start; 2 bad input;
3 the map does not hold what TEXT names (no route; `--anyway` routes to the best match).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from epg.cli.args import float_list, output_path, print_json
from epg.cli.search_args import add_search_options, hit_line, open_search, save_grid
from epg.io.text import printable
from epg.tasks.answers import navigate_answer
from epg.tasks.extract import extract_query
from epg.tasks.navigate import navigate, route_graph
from epg.viz.topdown import plot_topdown


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("navigate", help="plan a route to what a text names", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_search_options(p)
    p.set_defaults(k=10)
    p.add_argument("text", help='the goal, e.g. "the kitchen sink" or "Take me to the sofa"')
    p.add_argument("--from", dest="start", required=True, type=float_list((3, 4)),
                   metavar="X,Y,Z[,YAW_DEG]",
                   help="where the robot is, in the map's world frame (metres), and its heading: "
                        "degrees from the map's yaw reference axis (+x when up is +z; the world "
                        "axis least aligned with up, projected) towards up x that axis (+y); "
                        "write --from=-1,2,0 when X is negative")
    p.add_argument("--plot", type=output_path, metavar="PNG", help="top-down plot of the route")
    p.add_argument("--anyway", action="store_true",
                   help="route to the best match even when the map does not hold what TEXT names "
                        "(with a warning; exit 0)")
    return p


NOT_FOUND_EXIT = 3


def run(args: argparse.Namespace) -> int:
    search = open_search(args)
    query = extract_query(args.text)
    start, yaw = args.start[:3], (args.start[3] if len(args.start) == 4 else None)
    nav = navigate(search, query, start, yaw, k=args.k, anyway=args.anyway)
    if nav.goal is None or (not nav.found and not nav.anyway):
        if args.json:
            print_json(navigate_answer(nav))
        else:
            print(f"not found: {printable(nav.not_found_message)}; no route.")
            if nav.goal is not None:
                print("The closest match:")
                print(hit_line(1, nav.goal))
                print("(pass --anyway to go there regardless)")
        return NOT_FOUND_EXIT
    goal = nav.goal
    if args.plot:
        plot_topdown(search.graph, args.plot, nav.route.nodes, goal.node, start,
                     title=f'route to "{query}"')
    if args.save_grid:
        save_grid(search, [goal], args.save_grid, args.data_root)
    if nav.warning:
        print(f"epg navigate: warning: {nav.warning}", file=sys.stderr)
    if args.json:
        print_json(navigate_answer(nav))
        return 0 if nav.route.reachable else 1
    print(f'goal for "{printable(query)}":')
    print(hit_line(1, goal))
    if not nav.route.reachable:
        count = route_graph(search.graph).component_count
        print(f"unreachable: the goal is not connected to the node nearest the start "
              f"(node {nav.route.start}; the map has {count} separate components)")
        if nav.alternative is not None:
            print("best reachable alternative:")
            print(hit_line(1, nav.alternative))
        return 1
    print(f"route: the start and {len(nav.waypoints)} nodes, {nav.length_m:.2f} m "
          f"({nav.start_leg_m:.2f} m from "
          f"the start to node {nav.route.start}, then {nav.route.length_m:.2f} m along the graph)")
    x, y, z = nav.start_position
    yaw = "" if nav.start_yaw_deg is None else f" yaw {nav.start_yaw_deg:6.1f}"
    print(f"  {0:>3}. start       ({x:.2f}, {y:.2f}, {z:.2f}){yaw}")
    for i, w in enumerate(nav.waypoints, 1):
        x, y, z = w.position
        print(f"  {i:>3}. node {w.node:<6} ({x:.2f}, {y:.2f}, {z:.2f}) yaw {w.yaw_deg:6.1f}")
    return 0
