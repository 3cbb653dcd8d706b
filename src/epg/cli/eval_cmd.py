"""`epg eval reloc|redundancy`: reproduce the paper's Table II (re-localization) and Table I
(size and redundancy) on your data."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from epg.cli.args import (
    add_flags,
    add_json,
    add_quiet,
    add_reader_options,
    count,
    existing_path,
    float_in,
    float_list,
    frame_range,
    output_path,
    positive_float,
    print_json,
    reader_options,
    settings_from_args,
)
from epg.data.trajectory import read_trajectory
from epg.errors import EpgError
from epg.eval import redundancy
from epg.eval.html_report import write_report
from epg.eval.protocol import QUERY_FILTERS, Protocol, builtin_protocols, default_data_root
from epg.eval.reloc import METHODS, EvalOptions, evaluate, plot_confidence
from epg.eval.seeds import MAX_SEEDS, evaluate_seeds
from epg.eval.trajectory import ALIGNMENTS, DEFAULT_ALIGNMENT, trajectory_error
from epg.geometry.grid import GridConfig
from epg.geometry.points import VOXEL_RANGE
from epg.geometry.visibility import VisibilityConfig
from epg.graph.storage import is_map_file
from epg.io.atomic import check_output
from epg.io.images import PLOT_SUFFIXES


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("eval", help="reproduce the paper's tables", description=__doc__)
    inner = p.add_subparsers(dest="eval_command", metavar="WHAT", required=True)

    r = inner.add_parser("reloc", help="re-localization Recall@K (Table II)",
                         description="Build the protocol's map, re-localize its queries with every "
                                     "method and print the Table II layout.")
    r.add_argument("--protocol", required=True, metavar="NAME|FILE",
                   help=f"built-in ({', '.join(builtin_protocols())}) or a protocol .json")
    r.add_argument("--root", type=Path, default=None, metavar="DIR",
                   help="folder holding the protocol's datasets (default $EPG_DATA or ../shared/data)")
    add_flags(r, EvalOptions, "semantic", "codec", "localization")
    r.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset")
    add_flags(r, EvalOptions, "bundle_estimate")
    r.add_argument("--k-c", type=count(1, 1000), default=None,
                   help="candidates per bundle frame (protocol's)")
    r.add_argument("--stride", type=count(1), default=None,
                   help="frames between bundle frames (protocol's; 1 = consecutive, the paper)")
    r.add_argument("--weighting", choices=["uniform", "rank", "score"], default=None,
                   help="vote weights (protocol's; uniform = the paper)")
    r.add_argument("--query-filter", choices=list(QUERY_FILTERS), default=None,
                   help="keep queries with a map node within the coarse distance and angle (pose) "
                        "or the distance alone (position, the paper's rule); the protocol's by default")
    add_flags(r, EvalOptions, "max_queries")
    r.add_argument("--foreign", type=existing_path, action="append", default=[], metavar="DATASET",
                   help="a sequence from a place the map never saw (repeatable): reports how often "
                        "the map's verdict calls its bundles unknown")
    add_flags(r, EvalOptions, "max_foreign", "alignment_file", "device")
    add_reloc_outputs(r)
    add_quiet(r)
    r.set_defaults(_eval=run_reloc)

    d = inner.add_parser("redundancy", help="size and redundancy sweep (Table I)",
                         description="N_p, size, R_50 and R_25 for a sweep of grid sizes.")
    add_redundancy_arguments(d)
    d.set_defaults(_eval=run_redundancy)
    add_trajectory_parser(inner)
    return p


def add_reloc_outputs(r: argparse.ArgumentParser) -> None:
    """What `epg eval reloc` writes besides its table: JSON, per-query CSV, plots, the report,
    the map it built, and the generated-world seeds."""
    add_json(r, "the report (figures with their intervals)")
    r.add_argument("--csv", type=output_path, metavar="PATH", help="per-query results")
    r.add_argument("--pr-curve", type=output_path, metavar="PNG",
                   help="precision against coverage by confidence, per method")
    r.add_argument("--save-map", type=output_path, metavar="OUT.epg",
                   help="write the map the evaluation built, with the profile and verdict thresholds it "
                        "judged under: `epg locate OUT.epg ...` re-runs any query of the table")
    r.add_argument("--report", type=output_path, metavar="OUT.html",
                   help="one self-contained page: the table, PR curves by confidence, error CDFs")
    r.add_argument("--seeds", type=count(1, MAX_SEEDS), default=None, metavar="N",
                   help="generated-world protocols: generate N worlds (seeds 0..N-1), evaluate each, "
                        "report mean and spread of every figure")
    r.add_argument("--worlds", type=Path, default=None, metavar="DIR",
                   help="with --seeds: keep the generated worlds in DIR/seed-K (reused when present)")


def add_trajectory_parser(inner: Any) -> None:
    """`epg eval trajectory EST --gt GT [--align se3|sim3|none]`."""
    t = inner.add_parser("trajectory", help="APE and RPE of a trajectory against ground truth (evo's)",
                         description="APE: translation RMSE after Umeyama alignment; RPE over 1 m "
                                     "segments, in metres and degrees per metre (evo's definitions). "
                                     "TUM or KITTI files (KITTI rows are matched by index).")
    t.add_argument("estimate", type=existing_path, metavar="EST")
    t.add_argument("--gt", type=existing_path, required=True, metavar="GT")
    t.add_argument("--align", choices=ALIGNMENTS, default=DEFAULT_ALIGNMENT,
                   help="se3 (rigid), sim3 (with scale, for monocular) or none")
    add_json(t)
    t.set_defaults(_eval=run_trajectory)


def run_trajectory(args: argparse.Namespace) -> int:
    error = trajectory_error(read_trajectory(args.estimate), read_trajectory(args.gt), args.align)
    if args.json:
        print_json(error.to_dict())
        return 0
    print(f"APE ({error.alignment}, {error.matched} poses): RMSE {error.ape_rmse_m:.4f} m, mean "
          f"{error.ape_mean_m:.4f} m, median {error.ape_median_m:.4f} m, max {error.ape_max_m:.4f} m")
    print(f"RPE over 1 m ({error.rpe_pairs} pairs): {error.rpe_trans_rmse_m_per_m:.4f} m/m, "
          f"{error.rpe_rot_rmse_deg_per_m:.3f} deg/m")
    return 0


def run(args: argparse.Namespace) -> int:
    return int(args._eval(args) or 0)


def run_reloc(args: argparse.Namespace) -> int:
    if args.csv:
        check_output(args.csv, suffixes=(".csv",), what="table")
    if args.pr_curve:
        check_output(args.pr_curve, suffixes=PLOT_SUFFIXES, what="plot")
    if args.report:
        check_output(args.report, suffixes=(".html",), what="report")
    if args.save_map:
        check_output(args.save_map, what="map", replaceable=is_map_file)
    protocol = Protocol.load(args.protocol)
    overrides = {k: v for k, v in (("k_c", args.k_c), ("stride", args.stride),
                                   ("weighting", args.weighting)) if v is not None}
    if overrides:
        protocol = replace(protocol, bundle=replace(protocol.bundle, **overrides))
    if args.query_filter:
        protocol = replace(protocol, query_filter=args.query_filter)
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise EpgError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    options = settings_from_args(EvalOptions, args, methods=methods, foreign=tuple(args.foreign),
                                 data_root=args.root or default_data_root(), save_map=args.save_map)

    def log(message: str) -> None:
        if not args.quiet:
            print(message, file=sys.stderr)

    if args.seeds is not None:
        if args.csv or args.pr_curve or args.foreign or args.save_map:
            raise EpgError("--seeds writes the table, --json and --report; --csv, --pr-curve, "
                           "--foreign and --save-map work on one world (--root)")
        seeds = evaluate_seeds(protocol, options, args.seeds, args.worlds, progress=not args.quiet, log=log)
        if args.report:
            print(f"wrote {write_report(seeds, args.report)}", file=sys.stderr)
        print_json(seeds.to_json()) if args.json else print(seeds.markdown())
        return 0
    report = evaluate(protocol, options, progress=not args.quiet, log=log)
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    if args.report:
        print(f"wrote {write_report(report, args.report)}", file=sys.stderr)
    if args.csv:
        report.write_csv(args.csv)
        print(f"wrote {args.csv}", file=sys.stderr)
    if args.pr_curve:
        plot_confidence(report.rows, args.pr_curve)
        print(f"wrote {args.pr_curve}", file=sys.stderr)
    if args.json:
        print_json(report.to_json())
    else:
        print(report.markdown())
    return 0


def _setting(text: str) -> tuple[float, float, float]:
    """argparse type: DL,DTHETA_DEG,DPHI_DEG, checked like a GridConfig."""
    try:
        dl, dtheta, dphi = float_list(3)(text)
        grid = GridConfig(dl, dtheta, dphi)
    except (argparse.ArgumentTypeError, ValueError) as exc:
        raise argparse.ArgumentTypeError(f"expected DL,DTHETA_DEG,DPHI_DEG ({exc})") from None
    return grid.dl, grid.dtheta_deg, grid.dphi_deg


_setting.counts = (3,)  # type: ignore[attr-defined]


def add_redundancy_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Options of `epg eval redundancy`."""
    parser.add_argument("datasets", nargs="+", type=existing_path, metavar="DATASET")
    parser.add_argument("--setting", type=_setting, action="append", metavar="DL,DTHETA,DPHI",
                        help="grid cell sizes (metres, degrees, degrees); repeat; "
                             "default: the paper's four indoor rows")
    parser.add_argument("--frames", type=frame_range, metavar="A:B")
    parser.add_argument("--cloud", type=existing_path, metavar="CLOUD.ply|.npz",
                        help="scene cloud (default: the dataset mesh, else fused from depth)")
    parser.add_argument("--voxel", type=float_in(*VOXEL_RANGE), default=0.05,
                        help="voxel of the scene cloud used for visibility (0.05 m)")
    parser.add_argument("--max-range", type=positive_float(1e4), default=VisibilityConfig.max_range)
    parser.add_argument("--use-depth", action="store_true",
                        help="occlusion against each node's depth image instead of a z-buffer")
    parser.add_argument("--plot", type=output_path, metavar="PNG")
    add_json(parser, "the rows")
    add_reader_options(parser)
    return parser


def run_redundancy(args: argparse.Namespace) -> int:
    """Print Table I for the datasets (one map of all of them, offsets not applied)."""
    if args.plot:
        check_output(args.plot, args.datasets, PLOT_SUFFIXES, "plot")
    rows, cloud = redundancy.main(args.datasets, args.setting or redundancy.PAPER_SETTINGS,
                                  frames=args.frames, cloud=args.cloud, voxel=args.voxel,
                                  config=VisibilityConfig(max_range=args.max_range),
                                  use_depth=args.use_depth, plot=args.plot,
                                  reader_options=reader_options(args))
    print(f"scene cloud: {cloud.describe()}", file=sys.stderr)
    if args.json:
        print_json([r.to_dict() for r in rows])
    else:
        print(redundancy.table_markdown(rows, ", ".join(Path(p).name for p in args.datasets)))
    if args.plot:
        print(f"plot: {args.plot}", file=sys.stderr)
    return 0
