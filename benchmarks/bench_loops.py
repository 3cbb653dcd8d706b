"""Loop closure benchmark (docs/design.md section 29).

For each dataset: build the true map, re-pose it by seeded odometry drift (`epg correct
--drift`), close its loops (`epg loops`), and compare APE/RPE (`epg eval trajectory`, evo's
definitions) of the drifting map (the baseline) and the closed one against the dataset's
poses; every accepted loop is judged by ground truth (wrong: > 0.3 m or 5 deg off). Cost:
the pose graph of a generated chain of `--nodes` nodes with loops, solved whole (LM) and grown
node by node (iSAM2).

    python benchmarks/bench_loops.py --data /work/shared/data/7scenes-redkitchen --frames 0:3000 \
        --drift 3,2 --seed 0 --dl 0.2 --nodes 10000
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from epg.cli.main import main as epg
from epg.data.detect import open_sequence
from epg.data.frame import PosedSequence
from epg.data.trajectory import Trajectory, read_trajectory
from epg.eval.trajectory import associate, trajectory_error, umeyama
from epg.geometry.poses import pose_errors
from epg.geometry.trajectory import random_walk
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping.loops import (
    IncrementalPoseGraph,
    LoopEdge,
    dataset_trajectory,
    map_trajectory,
    optimise_poses,
)
from epg.tasks.loops import corrected_trajectory, find_loops, travelled
from epg.tasks.settings import MIN_TRAVEL_M
from epg.tasks.verdict import held_out_frames

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_correct import recalls


def run(cmd: list[str]) -> None:
    if epg(cmd) != 0:
        sys.exit(f"failed: epg {' '.join(cmd)}")


def closure(data: Path, out: Path, frames: str | None, drift: str, seed: int, localization: str,
            dl: float | None, icp_reference: bool = False, semantic: str = "none") -> dict:
    extra = (["--frames", frames] if frames else []) + (["--dl", str(dl)] if dl else [])
    run(["build", str(data), "-o", str(out / "true.epg"), "-q", "--semantic", semantic,
         "--localization", localization, *extra])
    run(["correct", str(out / "true.epg"), "--drift", drift, "--seed", str(seed),
         "-o", str(out / "drift.epg")])
    start = time.perf_counter()
    run(["loops", str(out / "drift.epg"), "--out", str(out / "fixed.epg"),
         "--report", str(out / "loops.json")])
    seconds = time.perf_counter() - start
    run(["trajectory", str(data), "--out", str(out / "gt.tum")])
    errors = {}
    for name in ("drift", "fixed"):
        run(["trajectory", str(out / f"{name}.epg"), "--out", str(out / f"{name}.tum")])
        errors[name] = trajectory_error(read_trajectory(out / f"{name}.tum"), read_trajectory(out / "gt.tum"))
    report = json.loads((out / "loops.json").read_text())
    graph, truth = load_map(out / "drift.epg"), open_sequence(data, "auto").pose_table()
    row = {int(i): r for r, i in enumerate(truth.indices.tolist())}
    true_poses = truth.poses[[row[int(f)] for f in graph.frame_index]]
    wrong, closed = 0, set()
    for loop in report["loops"]:
        if loop["accepted"]:
            a, b = true_poses[loop["earlier"]], true_poses[loop["later"]]
            dt, da = pose_errors(np.asarray(loop["relative"]), np.linalg.inv(a) @ b)
            wrong += int(dt[0] > 0.3 or da[0] > 5.0)
            closed.add((loop["earlier"], loop["later"]))
    revisits = true_revisits(graph, true_poses)
    reference = dataset_trajectory(open_sequence(data, "auto"))
    recall = held_out_recalls(out, reference)
    against_icp = ape_against_icp(out, open_sequence(data, "auto"), reference) if icp_reference else {}
    return {"nodes": report["nodes_before"], "candidates": report["candidates"],
            "accepted": report["accepted"],
            "wrong": wrong, "ape_drift_m": round(errors["drift"].ape_rmse_m, 4),
            "ape_closed_m": round(errors["fixed"].ape_rmse_m, 4),
            "ratio": round(errors["drift"].ape_rmse_m / max(errors["fixed"].ape_rmse_m, 1e-12), 2),
            "rpe_drift_deg_per_m": round(errors["drift"].rpe_rot_rmse_deg_per_m, 3),
            "rpe_closed_deg_per_m": round(errors["fixed"].rpe_rot_rmse_deg_per_m, 3),
            "loops_s": round(seconds, 1), "true_revisits": len(revisits),
            "revisits_closed": len(revisits & closed),
            "revisit_recall": round(len(revisits & closed) / max(len(revisits), 1), 3),
            "held_out_recall_0.5m_30deg": {k: {m: round(v[m][0], 3) for m in v} for k, v in recall.items()},
            "ape_against_icp_consistent_poses": against_icp,
            "query_answers": query_answers(out, data, reference) if semantic != "none" else {},
            "map_frame_offset": {k: offset(load_map(out / f"{k}.epg"), reference)
                                 for k in ("drift", "fixed")}}


def icp_consistent(true_map: EmbeddingPoseGraph, sequence: PosedSequence) -> Trajectory:
    """The dataset's trajectory corrected by the loops of its own (undrifted) map: poses its
    depth agrees with, where the dataset's own disagree with it by a few cm. Made by the same
    ICP the closer uses, so it favours the closed map; a second reference, not the truth."""
    optimised, _ = find_loops(true_map, [sequence])
    corrected = corrected_trajectory(true_map, optimised, sequence)
    table, truth = sequence.pose_table(), dataset_trajectory(sequence)
    order = np.argsort(table.indices if sequence.timestamps_nominal else table.timestamps, kind="stable")
    return Trajectory(truth.stamps, corrected.poses[order], "ICP-consistent")


def ape_against_icp(out: Path, sequence: PosedSequence, reference: Trajectory) -> dict[str, float]:
    """APE of the drifting and closed maps of `out` against `icp_consistent` poses."""
    icp = icp_consistent(load_map(out / "true.epg"), sequence)
    a, b = (trajectory_error(read_trajectory(out / f"{n}.tum"), icp).ape_rmse_m for n in ("drift", "fixed"))
    return {"reference_vs_dataset_m": round(trajectory_error(icp, reference).ape_rmse_m, 4),
            "ape_drift_m": round(a, 4), "ape_closed_m": round(b, 4), "ratio": round(a / max(b, 1e-12), 2)}


def held_out_recalls(out: Path, reference: Trajectory) -> dict[str, dict[str, list[float]]]:
    """Held-out re-localization recall on the true, drifting and closed maps of `out`, each
    judged against the true poses as they are and as moved into the map's own gauge
    (`NAME_aligned`, `map_frame`)."""
    held = held_out_frames(load_map(out / "true.epg"))
    recall: dict[str, dict[str, list[float]]] = {}
    if held is None:
        return recall
    emb, poses, runs = held
    bundles = [np.flatnonzero(runs == r) for r in np.unique(runs)]
    for name in ("true", "drift", "fixed"):
        graph = load_map(out / f"{name}.epg")
        recall[name] = recalls(graph, emb, poses, bundles)
        recall[f"{name}_aligned"] = recalls(graph, emb, map_frame(graph, reference) @ poses, bundles)
    return recall


def query_answers(out: Path, data: Path, reference: Trajectory) -> dict[str, dict[str, float]]:
    """Text queries of a generated world's objects (`bench_relevance.WORLD_NAMES`, those its
    labels.json has) on the true, drifting and closed maps of `out`: an answer (the top node)
    is `seen` when its frame's label image shows the object (>= 1 % of the pixels) and `right`
    when it is seen and the map's pose of it, moved into the truth's frame (`map_frame`), lies
    within 0.5 m / 30 deg of that frame's true pose: the place the map sends one to."""
    from bench_relevance import WORLD_NAMES

    from epg.tasks.query import MapSearch

    if not (data.parent / "labels.json").exists():
        return {}
    labels = json.loads((data.parent / "labels.json").read_text())
    ids = {name: int(i) for i, name in labels["labels"].items()}
    wanted = {o["label"] for o in labels["objects"]} & set(WORLD_NAMES)
    truth = open_sequence(data, "auto").pose_table()
    row = {int(i): r for r, i in enumerate(truth.indices.tolist())}
    out_rows: dict[str, dict[str, float]] = {}
    for name in ("true", "drift", "fixed"):
        graph = load_map(out / f"{name}.epg")
        to_truth = np.linalg.inv(map_frame(graph, reference))
        search, seen, right = MapSearch(graph), 0, 0
        for label in sorted(wanted):
            node = search.text(WORLD_NAMES[label], k=1)[0].node
            frame = int(graph.frame_index[node])
            image = cv2.imread(str(data / "labels" / f"{frame:06d}.png"), cv2.IMREAD_UNCHANGED)
            shows = image is not None and float(np.mean(image == ids[label])) >= 0.01
            dt, da = pose_errors(to_truth @ graph.poses[node], truth.poses[row[frame]])
            seen += int(shows)
            right += int(shows and dt[0] <= 0.5 and da[0] <= 30.0)
        search.close()
        out_rows[name] = {"queries": len(wanted), "seen": round(seen / len(wanted), 3),
                          "right": round(right / len(wanted), 3)}
    return out_rows


def map_frame(graph: EmbeddingPoseGraph, reference: Trajectory) -> NDArray[np.float64]:
    """The rigid transform [4, 4] from the reference's frame into the map's: the inverse of the
    SE(3) (Umeyama) alignment APE puts the map's node trajectory through. Held-out true poses
    moved by it are the truth in the map's own gauge, so re-localization is judged as APE is."""
    estimate = map_trajectory(graph)
    rows, ref_rows = associate(estimate, reference)
    R, t, _ = umeyama(estimate.poses[rows, :3, 3], reference.poses[ref_rows, :3, 3], False)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    return np.asarray(np.linalg.inv(A), np.float64)


def offset(graph: EmbeddingPoseGraph, reference: Trajectory) -> dict[str, float]:
    """How far the map's frame is from the reference's (metres, degrees): the gauge APE's
    alignment removes and unaligned re-localization does not."""
    dt, da = pose_errors(map_frame(graph, reference), np.eye(4))
    return {"m": round(float(dt[0]), 3), "deg": round(float(da[0]), 2)}


def true_revisits(graph: EmbeddingPoseGraph, poses: np.ndarray, within_m: float = 1.0,
                  within_deg: float = 30.0, travel_m: float = MIN_TRAVEL_M) -> set[tuple[int, int]]:
    """Node pairs that truly see one place again (true poses within 1 m / 30 deg) after at
    least `travel_m` of travel: the loops a perfect closer would find."""
    arc = travelled(graph, [open_sequence(graph.sequences[0]["root"], "auto")])
    order = np.argsort(graph.timestamps)
    out = set()
    for x, later in enumerate(order.tolist()):
        for earlier in order[:x].tolist():
            if arc[later] - arc[earlier] < travel_m:
                continue
            dt, da = pose_errors(poses[earlier], poses[later])
            if dt[0] <= within_m and da[0] <= within_deg:
                out.add((earlier, later))
    return out


def cost(nodes: int) -> dict:
    """Pose-graph cost on a generated chain with a loop every 50 nodes back 500 nodes."""
    poses, _ = random_walk(nodes, rate_hz=3.0, seed=0)
    loops = [LoopEdge(i - 500, i, np.linalg.inv(poses[i - 500]) @ poses[i]) for i in range(500, nodes, 50)]
    start = time.perf_counter()
    optimise_poses(poses, [np.arange(nodes, dtype=np.int64)], loops)
    whole = time.perf_counter() - start
    by_later = {e.later: e for e in loops}
    per_node = {}
    for skip in (1, 10):  # ours, and GTSAM's default as the baseline
        live = IncrementalPoseGraph(relinearize_skip=skip)
        start = time.perf_counter()
        for k in range(nodes):
            live.add_node(k, poses[k])
            if k in by_later:
                live.add_loop(by_later[k])
        per_node[skip] = round(1000 * (time.perf_counter() - start) / nodes, 3)
    return {"nodes": nodes, "loops": len(loops), "whole_map_lm_s": round(whole, 2),
            "live_per_node_ms": per_node[1], "live_per_node_ms_relinearize_skip_10": per_node[10]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, action="append", default=[], help="a dataset (repeatable)")
    p.add_argument("--frames", default=None)
    p.add_argument("--drift", default="2,1", help="PCT,DEG_PER_M")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--localization", default="color-histogram")
    p.add_argument("--semantic", default="none",
                   help="semantic encoder (e.g. conse): then text queries of a generated world's objects are "
                        "judged on the true, drifting and closed maps")
    p.add_argument("--dl", type=float, default=None, help="grid cell, metres (default: the environment's)")
    p.add_argument("--icp-reference", action="store_true",
                   help="also APE against the dataset's poses corrected by its own map's loops")
    p.add_argument("--nodes", type=int, default=10000, help="pose-graph cost at this many nodes (0: skip)")
    args = p.parse_args()
    for data in args.data:
        with tempfile.TemporaryDirectory() as tmp:
            print(data.name, json.dumps(closure(data, Path(tmp), args.frames, args.drift, args.seed,
                                                args.localization, args.dl, args.icp_reference,
                                                args.semantic)), flush=True)
    if args.nodes:
        print("cost", json.dumps(cost(args.nodes)), flush=True)


if __name__ == "__main__":
    main()
