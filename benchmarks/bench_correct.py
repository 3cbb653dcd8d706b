"""Corrections from SLAM on real frames (`epg correct`): does the corrected map re-localize as
the map built from the true poses does?

    python benchmarks/bench_correct.py [--work DIR] [--frames 500] [--scale 1.05] [--yaw 5]

7-Scenes RedKitchen (EPG_DATA): frames 0..--frames are built twice with the same fitted
encoders (effnet-vlad, one `epg fit-vocab` vocabulary and PCA, 0.2 m cells, held-out frames):
from the dataset's poses (the true map) and from the same poses with injected odometry drift
(`epg.geometry.trajectory.drifted`: every step --scale too long, the heading turning --yaw
deg per metre about the dataset's up; 5 % and 5 deg/m by default, since the camera travels
only a few metres in 500 RedKitchen frames and issue 22's 2 % and 0.5 deg/m move it 5 cm).
The drifting map is then corrected with the true trajectory (`correct_map`, the dataset at
hand: the grid is re-run). Queries: every 10th later frame (not in the maps) with its true
pose, and the true map's held-out frames; re-localized by the simple method (top-1 node) and
by bundle votes (windows of 15 of the later frames, 1/3 s apart as the map's profile spaces
them; the held-out runs). Printed: recall within 0.5 m / 30 deg and 0.25 m / 10 deg for the
true, drifting and corrected maps (the drifting map is the baseline), frames re-encoded, and
how far the corrected map is from the true one (cells, poses, embeddings).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from epg.data.detect import open_sequence
from epg.data.trajectory import RePosedSequence, Trajectory
from epg.geometry.poses import pose_errors
from epg.geometry.trajectory import drifted
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping import build, vocab
from epg.mapping.builder import SequenceInput, build_map
from epg.mapping.correct import build_config_of, correct_map
from epg.tasks.profile import map_profile
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import bundle_relocalize, simple_estimates
from epg.tasks.verdict import calibrate_and_store, held_out_frames

BUNDLE = 15
THRESHOLDS = ((0.5, 30.0), (0.25, 10.0))


def recalls(graph: EmbeddingPoseGraph, embeddings: NDArray[np.float32], poses: NDArray[np.float64],
            bundles: list[NDArray[np.int64]]) -> dict[str, list[float]]:
    """Simple (top-1) and bundle recall at each of THRESHOLDS."""
    search, profile = MapSearch(graph), map_profile(graph)
    simple = np.stack([simple_estimates(search, e, k=1)[0].pose for e in embeddings])
    found, truth = [simple], [poses]
    for rows in bundles:
        result = bundle_relocalize(search, embeddings[rows], poses[rows], profile.bundle_config(len(rows)))
        found.append(result.estimate.pose[None])
        truth.append(poses[rows[result.middle]][None])
    out = {}
    for name, estimate, pose in (("simple", found[0], truth[0]),
                                 ("bundle", np.concatenate(found[1:] or [np.zeros((0, 4, 4))]),
                                  np.concatenate(truth[1:] or [np.zeros((0, 4, 4))]))):
        if not len(estimate):
            continue
        dxyz, dang = pose_errors(estimate, pose)
        out[name] = [float(np.mean((dxyz <= m) & (dang <= d))) for m, d in THRESHOLDS]
    return out


def maps(rk: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    """The true map (built once into `work`), the drifting one and its correction."""
    words = work / "vocab.safetensors"
    if not words.exists():
        vocab.main([rk], words, frames=slice(0, args.frames), images=200)
    true_path = work / "true.epg"
    if not true_path.exists():
        build.main([rk], true_path, semantic="none", localization="effnet-vlad", frames=slice(0, args.frames),
                   vocab=words, dl=0.2, progress=False, before_save=lambda g: None)
    true = load_map(true_path)
    calibrate_and_store(true)
    sequence = open_sequence(rk)
    table = sequence.pose_table()
    truth = Trajectory(table.timestamps, table.poses, "dataset poses")
    up = sequence.up if sequence.up is not None else np.asarray(true.grid.up)
    odometry = Trajectory(table.timestamps, drifted(table.poses, args.scale, args.yaw, up), "drifted")
    encoders, _ = build.create_map_encoders("none", "effnet-vlad", words, progress=False)
    t0 = time.perf_counter()
    drift, _ = build_map([SequenceInput(RePosedSequence(sequence, odometry), "redkitchen",
                                        slice(0, args.frames))],
                         encoders, build_config_of(true), progress=False)
    calibrate_and_store(drift)
    t1 = time.perf_counter()
    corrected, report = correct_map(drift, truth, [sequence], encoders)
    calibrate_and_store(corrected)
    off, _ = pose_errors(odometry.poses[: args.frames], truth.poses[: args.frames])
    print(f"drift: up to {off.max():.2f} m off over frames 0-{args.frames - 1}; drifting build "
          f"{t1 - t0:.0f} s, correction {time.perf_counter() - t1:.0f} s: {report.reencoded_frames} "
          f"frames re-encoded, {report.reused_frames} reused, {report.held_out_encoded} held-out frames")
    same_nodes = (len(corrected) == len(true) and np.array_equal(corrected.keys, true.keys)
                  and np.array_equal(corrected.frame_index, true.frame_index))
    if same_nodes:
        gap = float(np.abs(corrected.embedding("localization").astype(np.float32)
                           - true.embedding("localization").astype(np.float32)).max())
        worst = float(pose_errors(corrected.poses, true.poses)[0].max())
        print(f"corrected map = true map: same cells and frames, poses within {worst:.1e} m, "
              f"embeddings within {gap:.1e} (fp16; batches of another size on ONNX Runtime)")
    else:
        print(f"corrected map differs from the true map: {len(corrected)} nodes against {len(true)}")
    return {"true": true, "drift": drift, "corrected": corrected, "sequence": sequence, "table": table,
            "encoders": encoders}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--scale", type=float, default=1.05)
    parser.add_argument("--yaw", type=float, default=5.0, help="heading drift, deg per metre")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="epg-correct-"))
    work.mkdir(parents=True, exist_ok=True)
    root = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    print(f"load average {os.getloadavg()[0]:.1f}; maps in {work}", file=sys.stderr)
    m = maps(root / "7scenes-redkitchen", work, args)
    sequence, table, encoder = m["sequence"], m["table"], m["encoders"]["localization"]
    later = np.arange(args.frames, sequence.num_frames, 10)
    later_emb = np.asarray(encoder.encode([sequence.frame(int(i)).image() for i in later]), np.float32)
    later_poses = table.poses[np.searchsorted(table.indices, later)]
    bundles = [np.arange(s, s + BUNDLE) for s in range(0, len(later) - BUNDLE + 1, 5)]
    held = held_out_frames(m["true"])
    assert held is not None, "the true map stores no held-out frames"
    held_emb, held_poses, runs = held
    held_bundles = [np.flatnonzero(runs == r) for r in np.unique(runs)]
    print("| map | nodes | later simple @0.5 m/30 deg | @0.25 m/10 deg | later bundles @0.5 m/30 deg | "
          "@0.25 m/10 deg | held-out simple @0.5 m/30 deg | held-out bundles @0.5 m/30 deg |")
    print("|---|---|---|---|---|---|---|---|")
    for name, key in (("true poses", "true"), ("drifting (baseline)", "drift"), ("corrected", "corrected")):
        graph = m[key]
        later_r = recalls(graph, later_emb, later_poses, bundles)
        held_r = recalls(graph, held_emb, held_poses, held_bundles)
        print(f"| {name} | {len(graph)} | {later_r['simple'][0]:.3f} | {later_r['simple'][1]:.3f} | "
              f"{later_r['bundle'][0]:.3f} | {later_r['bundle'][1]:.3f} | {held_r['simple'][0]:.3f} | "
              f"{held_r['bundle'][0]:.3f} |")
    print(f"({len(later)} later frames, {len(bundles)} later bundles of {BUNDLE}, {len(held_emb)} "
          f"held-out frames in {len(held_bundles)} runs)")


if __name__ == "__main__":
    main()
