"""`epg update MAP SESSION.epg -o OUT.epg [--stamp S] [--align]`: keep a map's places current
with a later session of them: revisited cells whose view changed take the session's view,
unchanged ones are confirmed, new cells are added; every node records when it was first and
last seen and how often it was confirmed (`epg changes` lists what changed)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from epg.cli.align_cmd import add_unverified
from epg.cli.align_cmd import report as alignment_lines
from epg.cli.args import add_output, existing_path, finite_float, float_in
from epg.errors import EpgError
from epg.graph.storage import load_map, save_map
from epg.io.atomic import check_output
from epg.mapping.merge import move_map
from epg.mapping.revisit import update_map
from epg.tasks.align import align_sessions
from epg.tasks.verdict import calibrate_and_store


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("update", help="update a map's places from a later session", description=__doc__)
    p.add_argument("map", type=existing_path, metavar="MAP.epg")
    p.add_argument("session", type=existing_path, metavar="SESSION.epg")
    add_output(p, "OUT.epg")
    p.add_argument("--stamp", type=finite_float(), default=None,
                   help="when the session was recorded, seconds (default: now, Unix time)")
    p.add_argument("--threshold", type=float_in(-1.0, 1.0), default=None,
                   help="cosine below which a revisit counts as changed, whatever its pose (default: "
                        "measured on the map, lower the further the revisit's pose is from the node's)")
    p.add_argument("--no-depth", action="store_true",
                   help="judge revisited cells by their views alone (default: by the sessions' depth where "
                        "both have it, which also judges the map's nodes the session saw from elsewhere)")
    p.add_argument("--align", action="store_true",
                   help="put the session into the map's frame first (epg align SESSION --to MAP)")
    add_unverified(p)
    return p


def run(args: argparse.Namespace) -> int:
    check_output(args.output, [args.map, args.session], what="map")
    graph, session = load_map(Path(args.map), verify=True), load_map(Path(args.session), verify=True)
    if args.align:
        alignment = align_sessions(session, graph, progress=sys.stderr.isatty()
                                   ).require_overlap(args.unverified)
        for line in alignment_lines(alignment):
            print(line, file=sys.stderr)
        session = move_map(session, alignment.transform)
    elif args.unverified:
        raise EpgError("--unverified goes with --align")
    updated, report = update_map(graph, session, time.time() if args.stamp is None else args.stamp,
                                 args.threshold, depth=not args.no_depth)
    calibrate_and_store(updated)
    save_map(updated, args.output)
    shared = (f"; {report.shared_cells} of its {report.session_nodes} nodes shared a cell with a later "
              "one (the latest applied)" if report.shared_cells else "")
    print(f"wrote {args.output}: {len(updated)} nodes (was {len(graph)}): {report.added} added, "
          f"{report.revisited} cells revisited: {len(report.changed)} changed (cosine below "
          f"{report.threshold:.3f} at the node's pose, {report.threshold_per_cell:.3f} lower per cell of "
          f"pose offset; {report.threshold_source}), {report.confirmed} confirmed{shared}", file=sys.stderr)
    if report.change_floor:
        undetermined = ", ".join(f"{n} {why}" for why, n in report.undetermined.items()) or "none"
        print(f"by the session's depth, of the other map nodes: {len(report.seen_changed)} seen changed "
              f"from elsewhere, {report.seen_unchanged} seen unchanged; undetermined: {undetermined} "
              f"(changed share {report.change_floor})", file=sys.stderr)
    return 0
