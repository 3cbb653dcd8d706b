"""`epg align SESSION.epg --to MAP.epg [--json]`: the transform that puts a session recorded in
another odometry frame into a map's world frame, found by the map's own re-localization of the
session's bundles, then ICP of the two scene clouds when both have one, else two-view geometry
of the maps' node images. Refuses (exit 2) when the sessions do not overlap, and when neither
clouds nor images verify the transform unless `--unverified`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from epg.cli.args import add_json, print_json
from epg.graph.storage import load_map
from epg.tasks.align import Alignment, align_sessions
from epg.tasks.settings import UNVERIFIED_HELP


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("align", help="find the transform that puts one session into a map's frame",
                       description=__doc__)
    p.add_argument("session", type=Path, metavar="SESSION.epg")
    p.add_argument("--to", type=Path, required=True, metavar="MAP.epg", help="the map whose frame is wanted")
    p.add_argument("--scale", action="store_true",
                   help="also estimate a scale (maps from monocular or NeRF poses)")
    p.add_argument("--no-icp", action="store_true", help="do not refine with the scene clouds")
    p.add_argument("--no-views", action="store_true",
                   help="do not verify with the node images when the maps have no scene clouds")
    add_unverified(p)
    add_json(p, "the transform (4x4, session to map), agreeing bundles, residual and verdict")
    return p


def add_unverified(p: argparse.ArgumentParser) -> None:
    p.add_argument("--unverified", action="store_true", help=UNVERIFIED_HELP)


def report(alignment: Alignment) -> list[str]:
    """What `epg align` prints for people."""
    T = alignment.transform
    yaw = float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
    lines = [f"transform (session -> map): translation ({T[0, 3]:.3f}, {T[1, 3]:.3f}, {T[2, 3]:.3f}) m, "
             f"yaw {yaw:.1f} deg, scale {alignment.scale:.4f}",
             f"{alignment.agreeing} of {alignment.bundles} bundles agree ({alignment.known} known), "
             f"residual {alignment.residual_m:.3f} m / {alignment.residual_deg:.2f} deg"]
    if alignment.unverified:
        lines.append("unverified: neither scene clouds nor node images checked the transform")
    if alignment.views:
        views = alignment.views
        residual = (f", residual {views['residual_m']:.3f} m / {views['residual_deg']:.2f} deg"
                    if views["agreeing_pairs"] else "")
        predicted = (f", {views['confirmed_pairs']} of {views['predicted_pairs']} pairs it puts side by side "
                     "confirm it" if views.get("predicted_pairs") else "")
        nodes = f"{views['session_nodes']} session / {views['map_nodes']} map nodes"
        lines.append(f"node images: {views['agreeing_pairs']} of {views['pairs']} matched pairs agree "
                     f"({nodes}){residual}{predicted}, "
                     + ("accepted" if views["accepted"] else f"not used ({views['reason']})"))
    if alignment.icp:
        icp = alignment.icp
        lines.append(f"cloud ICP: fitness {icp['fitness']:.2f}, moved {icp['moved_m']:.3f} m / "
                     f"{icp['moved_deg']:.2f} deg, " + ("accepted" if icp["accepted"] else
                                                       f"not used ({icp['reason']})"))
    lines.extend("  " + " ".join(f"{v:.6f}" for v in row) for row in T)
    return lines


def run(args: argparse.Namespace) -> int:
    alignment = align_sessions(load_map(args.session, verify=True), load_map(args.to, verify=True),
                               scale=args.scale, clouds=not args.no_icp, views=not args.no_views,
                               progress=sys.stderr.isatty()).require_overlap(args.unverified)
    if args.json:
        print_json(alignment.to_json())
    else:
        print("\n".join(report(alignment)))
    return 0
