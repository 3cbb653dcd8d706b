"""ICP refinement of re-localization candidates: speed of an icp-bundle, accuracy, success.

    python benchmarks/bench_icp.py [--method gicp] [--every 10] [--precise]

On 7-Scenes RedKitchen (set EPG_DATA; skipped when absent): the scene cloud is fused from the
map frames 0-499, queries are every `--every`-th frame of 500-999. Each query gets K_c = 5
initial guesses of two kinds:

- perturbed: its ground-truth pose moved by 0.1-0.5 m in a random direction and rotated by
  5-20 deg about a random axis (retrieval-like errors);
- map poses: the 5 map frames (0-499) closest to it (position, with viewing directions
  within 45 deg), i.e. what a perfect top-5 image retrieval would hand over.

Queries are grouped in bundles of K_b = 15 frames x K_c = 5 = 75 refinements; a bundle's time
includes reading and preparing its 15 depth clouds. Baseline in the same run: the same
coarse-to-fine ICP from scratch per candidate (`small_gicp.align` on the raw clouds, which
downsamples and estimates covariances of scene and query every time), on one bundle.
Success: refined within 5 cm and 2 deg of the ground truth. The floor line is ICP started at
the ground truth: the ground truth and the map's fused cloud disagree by that much.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from epg.data.detect import open_sequence
from epg.data.frame import PosedSequence
from epg.data.fusion import fuse_scene_cloud
from epg.geometry.camera import backproject
from epg.geometry.poses import pose_errors
from epg.tasks.icp import METHODS, IcpRefiner, frame_cloud

K_B, K_C = 15, 5
OK_M, OK_DEG = 0.05, 2.0
SCRATCH_TYPE = {"gicp": "GICP", "vgicp": "VGICP", "icp": "ICP", "plane": "PLANE_ICP"}


def perturbed(T: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
    """`T` moved 0.1-0.5 m and rotated 5-20 deg (random direction and axis)."""
    axis, direction = rng.normal(size=(2, 3))
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                     * np.radians(rng.uniform(5, 20))).as_matrix()
    P[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(0.1, 0.5)
    return P @ T if rng.random() < 0.5 else T @ P


def nearest_map_poses(T: NDArray[np.float64], map_poses: NDArray[np.float64],
                      k: int) -> NDArray[np.float64]:
    """The k map poses nearest to T in position among those looking within 45 deg of it."""
    dist = np.linalg.norm(map_poses[:, :3, 3] - T[:3, 3], axis=1)
    cos = map_poses[:, :3, 2] @ T[:3, 2]
    dist[cos < np.cos(np.radians(45))] = np.inf
    return map_poses[np.argsort(dist)[:k]]


def summary(name: str, before: NDArray[np.float64], after: NDArray[np.float64],
            accepted: NDArray[np.bool_]) -> None:
    def stats(e: NDArray[np.float64]) -> str:
        return (f"median {np.median(e[:, 0]) * 100:5.1f} cm {np.median(e[:, 1]):5.2f} deg, "
                f"p90 {np.percentile(e[:, 0], 90) * 100:5.1f} cm {np.percentile(e[:, 1], 90):5.2f} deg")

    ok = (after[:, 0] < OK_M) & (after[:, 1] < OK_DEG)
    used = np.where(accepted[:, None], after, before)
    print(f"  {name} ({len(before)} refinements)")
    print(f"    before ICP     {stats(before)}")
    print(f"    after ICP      {stats(after)}")
    print(f"    success        {ok.mean():6.1%} within {OK_M * 100:.0f} cm / {OK_DEG:.0f} deg "
          f"(before ICP: {((before[:, 0] < OK_M) & (before[:, 1] < OK_DEG)).mean():.1%})")
    print(f"    accepted       {accepted.mean():6.1%}; of those {ok[accepted].mean():.1%} succeed; "
          f"rejected ones that would have succeeded: {ok[~accepted].sum()}")
    print(f"    pose used      {stats(used)} (refined if accepted, else the guess)")


def scratch_icp(scene: NDArray[np.float64], query: NDArray[np.float64], T: NDArray[np.float64],
                refiner: IcpRefiner) -> NDArray[np.float64]:
    """The refiner's stages with nothing shared: every stage preprocesses both clouds anew."""
    for stage in refiner.stages:
        result = refiner.sg.align(scene, query, T, registration_type=SCRATCH_TYPE[refiner.method],
                                  voxel_resolution=stage.voxel, downsampling_resolution=stage.voxel,
                                  max_correspondence_distance=stage.max_correspondence,
                                  num_threads=refiner.num_threads,
                                  max_iterations=refiner.max_iterations)
        T = np.asarray(result.T_target_source)
    return T


def run(sequence: PosedSequence, args: argparse.Namespace) -> None:
    rng = np.random.default_rng(0)
    cloud = fuse_scene_cloud(sequence, frames=slice(0, 500), every=5, voxel=0.02)
    print(f"scene cloud (map frames 0-499): {cloud.describe()}")
    refiner = IcpRefiner(cloud.points, method=args.method, precise=args.precise)
    stages = ", ".join(f"{s.voxel:g} m / {s.max_correspondence:g} m" for s in refiner.stages)
    print(f"refiner: {args.method}, stages (voxel / max correspondence) {stages}; scene "
          f"preprocessed once in {refiner.preprocess_seconds * 1e3:.0f} ms "
          f"({' + '.join(str(n) for n in refiner.target_sizes)} target points)")

    table = sequence.pose_table()
    map_poses = table.poses[table.indices < 500]
    queries = [int(i) for i in table.indices if i >= 500][::args.every]
    kinds = {"perturbed": [], "map poses": []}
    truth = {}
    for q in queries:
        T = sequence.frame(q).pose
        truth[q] = T
        kinds["perturbed"].append(np.stack([perturbed(T, rng) for _ in range(K_C)]))
        kinds["map poses"].append(nearest_map_poses(T, map_poses, K_C))

    print(f"{len(queries)} queries (frames 500-999, every {args.every}th), K_c = {K_C} guesses each, "
          f"bundles of K_b = {K_B} frames = {K_B * K_C} refinements")
    prepared_of = {}
    first_ok: dict[str, tuple[float, NDArray[np.float64]]] = {}
    for kind, guesses in kinds.items():
        before, after, accepted, single, bundles, iterations = [], [], [], [], [], []
        for a in range(0, len(queries), K_B):
            t0 = time.perf_counter()
            for q, inits in zip(queries[a:a + K_B], guesses[a:a + K_B]):
                prepared = refiner.prepare(frame_cloud(sequence.frame(q), voxel=0.05))
                for r in refiner.refine_many(prepared, inits):
                    before.append(np.ravel(pose_errors(r.T_init, truth[q])))
                    after.append(np.ravel(pose_errors(r.T, truth[q])))
                    accepted.append(r.accepted)
                    single.append(r.seconds)
                    iterations.append(r.iterations)
                prepared_of[q] = prepared
            n = min(K_B, len(queries) - a)
            if n == K_B:
                bundles.append(time.perf_counter() - t0)
        summary(kind, np.array(before), np.array(after), np.array(accepted))
        first = np.array(after[:K_B * K_C])
        first_ok[kind] = ((first[:, 0] < OK_M) & (first[:, 1] < OK_DEG)).mean(), first
        print(f"    time           {np.mean(single) * 1e3:.1f} ms per refinement (median "
              f"{np.median(single) * 1e3:.1f}, {np.mean(iterations):.0f} iterations)")
        print(f"    bundle         {K_B * K_C} refinements incl. reading and preparing {K_B} depth "
              f"clouds: " + ", ".join(f"{b:.2f} s" for b in bundles)
              + f" = {np.mean(bundles) / (K_B * K_C) * 1e3:.1f} ms per refinement")
    floor_e = np.array([np.ravel(pose_errors(refiner.refine(prepared_of[q], truth[q]).T, truth[q]))
                        for q in queries])
    print(f"  floor: ICP from the ground truth moves {np.median(floor_e[:, 0]) * 100:.1f} cm / "
          f"{np.median(floor_e[:, 1]):.2f} deg (median), p90 {np.percentile(floor_e[:, 0], 90) * 100:.1f} cm")

    scene = cloud.points.astype(np.float64)
    t0 = time.perf_counter()
    errors = []
    n_scratch = 0
    for q, inits in zip(queries[:K_B], kinds["perturbed"][:K_B]):
        frame = sequence.frame(q)
        raw = backproject(frame.depth(), frame.intrinsics, None, 4, 4.0)
        for T in inits:
            errors.append(np.ravel(pose_errors(scratch_icp(scene, raw, T, refiner), truth[q])))
            n_scratch += 1
    dt = time.perf_counter() - t0
    e = np.array(errors)
    ok = ((e[:, 0] < OK_M) & (e[:, 1] < OK_DEG)).mean()
    mine_ok, mine = first_ok["perturbed"]
    print(f"  baseline, ICP from scratch per candidate (first bundle, perturbed): {dt:.2f} s for "
          f"{n_scratch} = {dt / n_scratch * 1e3:.0f} ms per refinement; success {ok:.1%}, median "
          f"{np.median(e[:, 0]) * 100:.1f} cm {np.median(e[:, 1]):.2f} deg")
    print(f"  refiner on the same bundle: success {mine_ok:.1%}, median "
          f"{np.median(mine[:, 0]) * 100:.1f} cm {np.median(mine[:, 1]):.2f} deg")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=METHODS, default="gicp")
    parser.add_argument("--every", type=int, default=10, help="query every N-th frame of 500-999")
    parser.add_argument("--precise", action="store_true", help="add a 0.05 m ICP stage")
    args = parser.parse_args()
    root = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
    kitchen = root / "7scenes-redkitchen"
    if not kitchen.is_dir():
        print(f"7-Scenes RedKitchen: skipped ({kitchen} not found; set EPG_DATA)")
        return
    run(open_sequence(kitchen, "7scenes"), args)


if __name__ == "__main__":
    main()
