"""`LoopSettings` (`epg loops`, `close_loops`) and `FleetSettings` (`epg fleet`, `build_fleet`):
declared once with their flags (`epg.flags.setting`, docs/design.md section 34).

A light module (no NumPy, FAISS, ICP or Ray import), so the settings and their defaults can be
read and the flags generated without loading the loop closer or the fleet build.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from epg.flags import count, float_in, non_negative_float, setting

CANDIDATES_PER_NODE = 3
MIN_TRAVEL_M = 2.0
MIN_FITNESS = 0.6
INLIER_M = 0.05
"""A depth point ICP brought this close to the earlier view's counts toward the fitness."""
DRIFT_FRACTION = 0.05
DRIFT_FLOOR_M = 0.2
DRIFT_DEG_PER_M = 3.0
DRIFT_FLOOR_DEG = 5.0
ACROSS_MIN_FITNESS = 0.75
"""Across sequences of a merged map a loop's ICP fit must cover this much, whatever `min_fitness`."""
UNVERIFIED_HELP = ("accept an alignment the bundles agree on that neither scene clouds nor node "
                   "images could verify; look-alike places can agree on a wrong one")
"""`--unverified` of `epg align`, `epg merge --align` and `epg fleet`."""


@dataclass(frozen=True)
class LoopSettings:
    """How loops are looked for and judged: candidates per node, how far back a candidate must
    lie, how well ICP must fit and how far the odometry can have drifted (defaults: the module
    constants, which the help shows)."""

    candidates_per_node: int = setting(
        CANDIDATES_PER_NODE, flag="--candidates", type=count(1, 100), metavar="N",
        help="candidates verified per node, most alike first, until one is accepted "
             "(default {default}; fewer: faster, fewer loops)")
    min_travel_m: float = setting(
        MIN_TRAVEL_M, flag="--min-travel", type=non_negative_float(), metavar="M",
        help="metres a candidate must lie back along the trajectory (default {default:g} m; a "
             "node's look-alikes are mostly the nodes just before it)")
    min_fitness: float = setting(
        MIN_FITNESS, type=float_in(0, 1), metavar="F",
        help=f"fraction of the later view's depth points ICP must bring within {INLIER_M * 100:g} cm "
             f"of the earlier's (0-1, default {{default:g}}; across sequences at least "
             f"{ACROSS_MIN_FITNESS:g})")
    drift_fraction: float = setting(
        DRIFT_FRACTION, type=non_negative_float(), metavar="F",
        help=f"drift bound: a loop may move a node by this fraction of the metres travelled "
             f"between the two visits plus {DRIFT_FLOOR_M:g} m (default {{default:g}} m per metre)")
    drift_deg_per_m: float = setting(
        DRIFT_DEG_PER_M, type=non_negative_float(), metavar="DEG",
        help=f"drift bound in turn: degrees per metre travelled between the two visits a loop may "
             f"turn a node by, plus {DRIFT_FLOOR_DEG:g} deg (default {{default:g}} deg/m)")


@dataclass(frozen=True)
class FleetSettings:
    """How `build_fleet` builds and merges a fleet beyond the sessions' `BuildSettings` (whose
    `policy` also decides a cell two sessions share): the cluster, where the session maps go,
    and what the aligned merge accepts."""

    address: str | None = setting(
        "", flag="--ray", metavar="ADDRESS",
        help="the Ray cluster ('auto' for the one 'ray start' joined, HOST:PORT, ray://HOST:10001, "
             "'local' for one in this process; default: Ray's choice)")
    sessions_dir: Path | None = setting(  # noqa: RUF009 (a field: setting() is dataclasses.field)
        None, type=Path, metavar="DIR",
        help="where the session maps are written (default: MAP.sessions/, on a file system every "
             "node shares)")
    align_scale: bool = setting(False, action="store_true",
                                help="also estimate each session's scale (as 'epg merge --align --scale')")
    unverified: bool = setting(False, action="store_true", help=UNVERIFIED_HELP)
    require_all: bool = setting(
        False, action="store_true",
        help="fail, writing nothing, when a session does not align (default: leave it out and say so)")
