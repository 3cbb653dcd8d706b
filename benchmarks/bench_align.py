"""Session alignment (`epg align`): is a session moved into another odometry frame put back?

    python benchmarks/bench_align.py [--work DIR] [--trials 10] [--json OUT.json] [--worlds-only]
                                     [--kitti SEQUENCE_DIR [--kitti-dl M]] [--kitti-only]

Maps (built once into --work, reused when there; effnet-vlad with one vocabulary per place,
fitted with `epg fit-vocab` on both sessions, 0.2 m cells for RedKitchen so a 500-frame half
has the 30 nodes a verdict needs, scene clouds stored):
- RedKitchen (EPG_DATA 7-Scenes): the map is frames 0-499, the session frames 500-999;
- two walks of generated world 1 (walk1 the map, walk2 the session), and walk2 of worlds 2, 3;
- the instant-ngp fox, built with RedKitchen's vocabulary (no depth: no cloud);
- the two walks of world 4 with 3 rooms and 300 frames (its own vocabulary, no clouds): they see
  no common place, but two of its rooms look alike turned by 180 deg (a refusal case);
`--worlds-only` leaves RedKitchen and the fox out.
- `--kitti SEQUENCE_DIR` (a KITTI odometry sequence, `.../sequences/NN` with its poses; no
  depth, so no clouds): the map is its first half, the session its second (they share the
  places the drive passes twice), with the sequence's own vocabulary and the outdoor grid
  (`--kitti-dl` sets another cell size); `--kitti-only` runs that case alone.
Each trial moves the session by a random rigid transform (up to 20 m, any yaw, a tilt of up to
5 deg) with `move_map` and aligns it with and without the clouds (`align_sessions`; without,
the node images verify and refine it, `epg.tasks.align_views`); errors are
the rotation of `found @ moved` and the RMS position error over the session's nodes (of the
known alignments, and of the unverified ones `--unverified` would accept).
Refusal cases (another world, fox against RedKitchen both ways) count how often `epg align`
refused. The baseline beside them is the identity (what `epg merge` without `--offset` does).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from epg.geometry.poses import pose_errors, rotation_angle
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping import build, vocab
from epg.mapping.merge import move_map
from epg.tasks.align import align_sessions
from epg.tasks.verdict import calibrate_and_store

TILT_DEG = 5.0
SPAN_M = 20.0


def built(work: Path, name: str, dataset: Path, vocabulary: Path, frames: slice | None = None,
          cloud: float | None = 0.05, **settings: Any) -> EmbeddingPoseGraph:
    out = work / f"{name}.epg"
    if not out.exists():
        build.main([dataset], out, semantic="none", localization="effnet-vlad", frames=frames,
                   vocab=vocabulary, scene_cloud=cloud, progress=False, before_save=calibrate_and_store,
                   **settings)
    return load_map(out)


def fitted(work: Path, name: str, datasets: list[Path], frames: slice | None = None,
           images: int = 200) -> Path:
    out = work / f"{name}.safetensors"
    if not out.exists():
        vocab.main(datasets, out, frames=frames, images=images)
    return out


def random_move(rng: np.random.Generator, up: np.ndarray) -> np.ndarray:
    axis = np.cross(up, rng.normal(size=3))
    tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, TILT_DEG)))
    yaw = Rotation.from_rotvec(up / np.linalg.norm(up) * rng.uniform(-np.pi, np.pi))
    T = np.eye(4)
    T[:3, :3] = (tilt * yaw).as_matrix()
    direction = rng.normal(size=3)
    T[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(0, SPAN_M)
    return T


def errors(found: np.ndarray, moved: np.ndarray, session: EmbeddingPoseGraph) -> tuple[float, float]:
    E = found @ moved
    dxyz, _ = pose_errors(E @ session.poses, session.poses)
    return float(np.sqrt(np.mean(dxyz ** 2))), float(np.degrees(rotation_angle(E[:3, :3])))


def own_rows(name: str, target: EmbeddingPoseGraph, session: EmbeddingPoseGraph, trials: int,
             rng: np.random.Generator, with_clouds: tuple[bool, ...] = (True, False)
             ) -> list[dict[str, Any]]:
    rows = []
    for trial in range(trials):
        T = random_move(rng, np.asarray(target.grid.up))
        moved = move_map(session, T)
        for clouds in with_clouds:
            t0 = time.perf_counter()
            found = align_sessions(moved, target, clouds=clouds)
            dxyz, dang = errors(found.transform, T, session)
            base = errors(np.eye(4), T, session)
            rows.append({"case": name, "clouds": clouds, "trial": trial, "verdict": found.verdict,
                         "unverified": found.unverified,
                         "agreeing": found.agreeing, "bundles": found.bundles, "error_m": round(dxyz, 4),
                         "error_deg": round(dang, 3), "identity_m": round(base[0], 2),
                         "identity_deg": round(base[1], 1), "icp": found.icp, "views": found.views,
                         "verified_by": found.verified_by, "reason": found.reason,
                         "seconds": round(time.perf_counter() - t0, 2)})
            print(json.dumps(rows[-1]), file=sys.stderr)
    return rows


def refusal_rows(name: str, target: EmbeddingPoseGraph, session: EmbeddingPoseGraph, trials: int,
                 rng: np.random.Generator) -> list[dict[str, Any]]:
    rows = []
    for trial in range(trials):
        moved = move_map(session, random_move(rng, np.asarray(target.grid.up)))
        for clouds in (True, False):
            found = align_sessions(moved, target, clouds=clouds)
            rows.append({"case": name, "clouds": clouds, "trial": trial, "verdict": found.verdict,
                         "unverified": found.unverified, "agreeing": found.agreeing, "known": found.known,
                         "views": found.views})
            print(json.dumps(rows[-1]), file=sys.stderr)
    return rows


def table(own: list[dict[str, Any]], refused: list[dict[str, Any]]) -> list[str]:
    lines = ["| case | clouds | trials | aligned (known) | unverified | within 5 cm / 1 deg | "
             "within 25 cm / 3 deg | median error | worst error | identity (baseline) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for case in dict.fromkeys(r["case"] for r in own):
        for clouds in (True, False):
            rs = [r for r in own if r["case"] == case and r["clouds"] == clouds]
            if not rs:
                continue
            known = sum(r["verdict"] == "known" for r in rs)
            ok = [r for r in rs if r["verdict"] == "known" or r["unverified"]]
            m = np.array([r["error_m"] for r in ok]) if ok else np.array([np.nan])
            d = np.array([r["error_deg"] for r in ok]) if ok else np.array([np.nan])
            fine = sum(r["error_m"] <= 0.05 and r["error_deg"] <= 1 for r in ok)
            coarse = sum(r["error_m"] <= 0.25 and r["error_deg"] <= 3 for r in ok)
            lines.append(f"| {case} | {'yes' if clouds else 'no'} | {len(rs)} | {known} | "
                         f"{sum(r['unverified'] for r in rs)} | {fine} | "
                         f"{coarse} | {np.median(m):.3f} m / {np.median(d):.2f} deg | "
                         f"{m.max():.3f} m / {d.max():.2f} deg | "
                         f"{np.median([r['identity_m'] for r in rs]):.1f} m / "
                         f"{np.median([r['identity_deg'] for r in rs]):.0f} deg |")
    lines += ["", "| refusal case | clouds | trials | refused | refused with --unverified |",
              "|---|---|---|---|---|"]
    for case in dict.fromkeys(r["case"] for r in refused):
        for clouds in (True, False):
            rs = [r for r in refused if r["case"] == case and r["clouds"] == clouds]
            lines.append(f"| {case} | {'yes' if clouds else 'no'} | {len(rs)} | "
                         f"{sum(r['verdict'] != 'known' for r in rs)} | "
                         f"{sum(r['verdict'] != 'known' and not r['unverified'] for r in rs)} |")
    return lines


def kitti_rows(work: Path, sequence: Path, trials: int, rng: np.random.Generator, dl: float | None
               ) -> list[dict[str, Any]]:
    """The KITTI case: the sequence's second half aligned to its first, without clouds."""
    from epg.data.kitti import KittiSequence

    frames = KittiSequence(sequence).num_frames
    half = frames // 2
    name = f"kitti-{sequence.name}"
    kvocab = fitted(work, f"{name}-vocab", [sequence], slice(0, frames), images=200)
    cells = {} if dl is None else {"dl": dl}
    first = built(work, f"{name}-a", sequence, kvocab, slice(0, half), cloud=None, **cells)
    second = built(work, f"{name}-b", sequence, kvocab, slice(half, frames), cloud=None, **cells)
    case = f"KITTI {sequence.name} {half}-{frames - 1} -> 0-{half - 1}"
    return own_rows(case, first, second, trials, rng, with_clouds=(False,))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=None, help="where maps are built (and reused)")
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--refusal-trials", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--worlds-only", action="store_true", help="leave RedKitchen and the fox out")
    parser.add_argument("--kitti", type=Path, default=None, metavar="SEQUENCE_DIR",
                        help="a KITTI odometry sequence: its second half aligned to its first")
    parser.add_argument("--kitti-dl", type=float, default=None, help="cell size for the KITTI maps")
    parser.add_argument("--kitti-only", action="store_true", help="run the KITTI case alone")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="epg-align-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.kitti_only:
        if args.kitti is None:
            parser.error("--kitti-only needs --kitti SEQUENCE_DIR")
        rows = kitti_rows(work, args.kitti, args.trials, np.random.default_rng(0), args.kitti_dl)
        report(rows, [], args.json)
        return
    root = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    rk, fox = root / "7scenes-redkitchen", root / "nerf-fox"
    for seed in (1, 2, 3):
        if not (work / f"world-{seed}").exists():
            from epg.world.generate import generate_world
            generate_world(work / f"world-{seed}", seed=seed, rooms=2, frames=400, width=160, height=120)
    alike = work / "world-4-rooms-3"
    if not alike.exists():
        from epg.world.generate import generate_world
        generate_world(alike, seed=4, rooms=3, frames=300, width=160, height=120)
    print(f"load average {os.getloadavg()[0]:.1f}; maps in {work}", file=sys.stderr)
    w_vocab = fitted(work, "w-vocab", [work / "world-1" / "walk1", work / "world-1" / "walk2"],
                     images=100)
    alike_vocab = fitted(work, "w4-vocab", [alike / "walk1", alike / "walk2"], images=100)
    maps = {"w1-walk1": built(work, "w1-walk1", work / "world-1" / "walk1", w_vocab),
            "w1-walk2": built(work, "w1-walk2", work / "world-1" / "walk2", w_vocab),
            "w2-walk2": built(work, "w2-walk2", work / "world-2" / "walk2", w_vocab),
            "w3-walk2": built(work, "w3-walk2", work / "world-3" / "walk2", w_vocab),
            "w4-walk1": built(work, "w4-walk1", alike / "walk1", alike_vocab, cloud=None),
            "w4-walk2": built(work, "w4-walk2", alike / "walk2", alike_vocab, cloud=None)}
    rng = np.random.default_rng(0)
    own, refused = [], []
    if not args.worlds_only:
        rk_vocab = fitted(work, "rk-vocab", [rk], slice(0, 1000))
        maps |= {"rk-a": built(work, "rk-a", rk, rk_vocab, slice(0, 500), dl=0.2),
                 "rk-b": built(work, "rk-b", rk, rk_vocab, slice(500, 1000), dl=0.2),
                 "fox": built(work, "fox", fox, rk_vocab, cloud=None, dl=0.2)}
        own += own_rows("RedKitchen 500-999 -> 0-499", maps["rk-a"], maps["rk-b"], args.trials, rng)
    own += own_rows("world 1 walk2 -> walk1", maps["w1-walk1"], maps["w1-walk2"], args.trials, rng)
    refused += refusal_rows("world 2 walk2 -> world 1 walk1", maps["w1-walk1"], maps["w2-walk2"],
                            args.refusal_trials, rng)
    refused += refusal_rows("world 3 walk2 -> world 1 walk1", maps["w1-walk1"], maps["w3-walk2"],
                            args.refusal_trials, rng)
    refused += refusal_rows("world 4 (3 rooms) walk2 -> walk1, no common place", maps["w4-walk1"],
                            maps["w4-walk2"], args.refusal_trials, rng)
    if not args.worlds_only:
        trials = args.refusal_trials
        refused += refusal_rows("fox -> RedKitchen 0-499", maps["rk-a"], maps["fox"], trials, rng)
        refused += refusal_rows("RedKitchen 500-999 -> fox", maps["fox"], maps["rk-b"], trials, rng)
    if args.kitti is not None:
        own += kitti_rows(work, args.kitti, args.trials, rng, args.kitti_dl)
    report(own, refused, args.json)


def report(own: list[dict[str, Any]], refused: list[dict[str, Any]], out: Path | None) -> None:
    print("\n".join(table(own, refused)))
    if out:
        out.write_text(json.dumps({"own": own, "refused": refused}, indent=1))


if __name__ == "__main__":
    main()
