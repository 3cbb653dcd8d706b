"""`epg view MAP`: look at a map in 3-D, live in the browser or as one offline HTML file.

Draws a frustum per node (coloured by --query similarity, else by time along the walk) with
the node's image inside it (thumbnails within --image-budget; click one in the live viewer to
see it large), the edges, a route (--route-from X,Y,Z --route-to "TEXT"), the scene cloud
(stored in the map, or --cloud), a floor grid with its scale and, with --partition, the grid's
angular partition as a labelled diagram beside the map. The view opens fitted to the map.
Without --html it serves a live viewer until Ctrl-C; with
--html it writes a self-contained page that opens offline and exits.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_device,
    add_k,
    count,
    existing_path,
    float_list,
    non_negative_float,
    output_path,
    port_number,
    positive_float,
)
from epg.errors import EpgError
from epg.graph.storage import load_map
from epg.io.atomic import check_output
from epg.tasks.query import MapSearch


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("view", help="3-D viewer of a map (live, or an offline HTML file)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map", type=Path, metavar="MAP.epg")
    p.add_argument("--html", type=output_path, metavar="OUT.html",
                   help="write a self-contained offline page instead of serving")
    p.add_argument("--query", metavar="TEXT", help="colour the nodes by similarity to TEXT")
    p.add_argument("--route-from", type=float_list(3), metavar="X,Y,Z",
                   help="draw the route from here (with --route-to; write --route-from=-1,2,0 "
                   "when X is negative)")
    p.add_argument("--route-to", metavar="TEXT", help='the route\'s goal, e.g. "the sofa"')
    p.add_argument("--cloud", type=existing_path, metavar="PATH",
                   help="scene cloud to draw (.ply or .npz; default: the one stored in the map)")
    p.add_argument("--max-points", type=count(0), default=200_000, metavar="N",
                   help="scene cloud points drawn at most (200000)")
    p.add_argument("--frustum-size", type=positive_float(1e3), metavar="M",
                   help="frustum depth in metres (default: half the grid's dl)")
    p.add_argument("--partition", action="store_true",
                   help="draw the angular partition sphere beside the map (a diagram of directions)")
    p.add_argument("--no-partition", action="store_true", help="leave it out (the default)")
    p.add_argument("--image-budget", type=non_negative_float(), default=3.0, metavar="MB",
                   help="node thumbnails drawn in all, megabytes (3; 0 for none)")
    p.add_argument("--data-root", type=Path, metavar="DIR",
                   help="where the map's dataset lies now, if it moved (for the node images)")
    p.add_argument("--ceiling", action="store_true",
                   help="draw the whole cloud (default: cut it above the highest camera, so the "
                        "view looks into the rooms)")
    p.add_argument("--port", type=port_number, default=8080, help="live viewer port (8080; the next free one "
                   "when taken)")
    p.add_argument("--host", default="127.0.0.1",
                   help="live viewer address (127.0.0.1; 0.0.0.0 to share on the network)")
    add_k(p, 5, "results listed per live query", maximum=1000)
    add_device(p)
    return p


def _cloud_points(path: Path | None) -> Any:
    if path is None:
        return None
    from epg.data.cloudfile import load_scene_cloud

    return load_scene_cloud(path).points


def run(args: argparse.Namespace) -> int:
    from epg.tasks.extract import extract_query
    from epg.tasks.navigate import navigate
    from epg.viz.scene3d import build_scene, text_scores

    if (args.route_from is None) != (args.route_to is None):
        raise EpgError("--route-from and --route-to go together")
    if args.max_points < 0:
        raise EpgError(f"--max-points must be 0 or more, got {args.max_points}")
    if args.frustum_size is not None and not args.frustum_size > 0:
        raise EpgError(f"--frustum-size must be positive, got {args.frustum_size}")
    if args.html is not None:
        from epg.viz.viewer import HTML_SUFFIXES

        check_output(args.html, [args.map, *([args.cloud] if args.cloud else [])], HTML_SUFFIXES, "page")
    graph = load_map(args.map)
    search = MapSearch(graph, device=args.device, data_root=args.data_root)
    scores, captions, path, goal = None, [], [], None
    if args.query is not None:
        scores = text_scores(search, args.query)
        captions.append(f'colour: relevance to "{args.query}" (0-1, found from 0.5)')
    if args.route_to is not None:
        if not len(graph):
            raise EpgError("the map has no nodes to route over")
        query = extract_query(args.route_to)
        nav = navigate(search, query, args.route_from)
        if nav.goal is None or not nav.found:
            raise EpgError(f"--route-to: {nav.not_found_message}")
        goal, path = nav.goal.node, nav.route.nodes
        if nav.route.reachable:
            captions.append(f'route to "{query}": node {goal}, {len(path)} nodes, {nav.route.length_m:.2f} m')
        else:
            captions.append(f'goal "{query}" (node {goal}) is not reachable from the start')
            print(f"epg view: the goal (node {goal}) is not connected to the start; drawing no route",
                  file=sys.stderr)
        if scores is None:
            scores = text_scores(search, query)
    scene = build_scene(graph, scores=scores, path=path, goal=goal, start=args.route_from,
                        score_label="relevance" if scores is not None else "score",
                        points=_cloud_points(args.cloud), max_points=args.max_points,
                        frustum_scale=args.frustum_size, partition=args.partition and not args.no_partition,
                        thumbnails=args.image_budget > 0, thumbnail_budget=int(args.image_budget * 1e6),
                        data_root=None if args.data_root is None else str(args.data_root),
                        clip_ceiling=not args.ceiling,
                        title=f"{args.map.name}: {len(graph)} nodes", caption="; ".join(captions))
    from epg.viz.viewer import export_html, serve

    if args.html is not None:
        out = export_html(scene, args.html)
        print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)", file=sys.stderr)
        return 0
    viewer = serve(scene, port=args.port, host=args.host, search=search, k=args.k)
    print(f"epg view: {viewer.url} (Ctrl-C to stop)", flush=True)
    if viewer.query_problem is not None:
        print(f"epg view: no text queries in the viewer: {viewer.query_problem}", file=sys.stderr)
    viewer.wait()
    return 0
