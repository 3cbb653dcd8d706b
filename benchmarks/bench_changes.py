"""Places that stay current (`epg update`): are the cells whose view changed found, and only them?

    python benchmarks/bench_changes.py [--work DIR] [--moved 4] [--seed 1] [--worlds-only]

A generated world (--seed, default 1; 2 rooms, 400 frames at 160x120) is rendered twice: as
is, and with `--moved` pieces of furniture displaced 0.5-0.9 m during walk2 (`epg world
generate --moved-objects`).
The map is walk1 of the unchanged world (another route: few cells are revisited) or its walk2
(the same route patrolled again: every cell is); the sessions are walk2 of the unchanged world
(the baseline: nothing changed, so every flag is a false alarm) and walk2 of the changed one
(effnet-vlad, one vocabulary fitted on the world's walks; maps built once into --work, reused).
Both walk2 renders share every pose, so the truth is exact: a revisited cell changed when the
session node's depth image differs from the unchanged render's at the same pose (more than
CHANGED_PIXELS of its pixels by more than 5 cm). Prints precision and recall of the changed
cells against that truth.

Changes seen from the session's depth (`seen_changes`, docs/design.md section 31) are judged per
map node, wherever the session looks from: the truth for a node is its view rendered again in
the changed world (the changed scene, rebuilt from the seed in a child process, at the node's
pose) against its own depth, by the same rule. Rows count the nodes judged changed, unchanged
and undetermined, and precision and recall over the nodes judged. With EPG_DATA's RedKitchen
(unless --worlds-only) its frames 500-999 are judged against a map of frames 0-499 (0.2 m cells,
colour histograms: the depth judgement does not use the embeddings): nothing changed there, so
every node called changed is a false alarm of real depth and real poses.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from epg.geometry.poses import rotation_angle
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping import build, vocab
from epg.mapping.merge import move_map
from epg.mapping.revisit import update_map
from epg.mapping.seen_changes import seen_changes
from epg.tasks.align import align_sessions
from epg.tasks.verdict import calibrate_and_store

CHANGED_PIXELS = 0.02


def world(work: Path, name: str, moved: int, seed: int = 1) -> Path:
    out = work / name
    if not out.exists():
        from epg.world.generate import generate_world
        generate_world(out, seed=seed, rooms=2, frames=400, width=160, height=120, moved_objects=moved)
    return out


def built(work: Path, name: str, dataset: Path, vocabulary: Path) -> EmbeddingPoseGraph:
    out = work / f"{name}.epg"
    if not out.exists():
        build.main([dataset], out, semantic="none", localization="effnet-vlad", vocab=vocabulary,
                   progress=False, before_save=calibrate_and_store)
    return load_map(out)


def view_changed(before: Path, after: Path, frame: str) -> bool:
    depth = f"depth/{Path(frame).stem}.png"
    a = cv2.imread(str(before / depth), cv2.IMREAD_UNCHANGED).astype(np.float64)
    b = cv2.imread(str(after / depth), cv2.IMREAD_UNCHANGED).astype(np.float64)
    return float(np.mean(np.abs(a - b) > 50)) > CHANGED_PIXELS


def score(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, before: Path, after: Path,
          depth: bool = True) -> dict[str, Any]:
    node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
    revisits = [(j, tuple(k)) for j, k in enumerate(session.keys.tolist()) if tuple(k) in node_of]
    truth = {key for j, key in revisits if view_changed(before, after, session.frame_paths[j])}
    updated, report = update_map(graph, session, 1.0, depth=depth)
    found = {tuple(updated.keys[i].tolist()) for i in report.changed}
    hits = len(found & truth)
    return {"revisited": len(revisits), "truly_changed": len(truth), "flagged": len(found), "hits": hits,
            "precision": round(hits / len(found), 3) if found else None,
            "recall": round(hits / len(truth), 3) if truth else None,
            "threshold": round(report.threshold, 4), "per_cell": round(report.threshold_per_cell, 4),
            "threshold_source": report.threshold_source}


MOVE = np.array([[0.0, -1.0, 0.0, 7.0], [1.0, 0.0, 0.0, -3.0], [0.0, 0.0, 1.0, 0.2], [0.0, 0.0, 0.0, 1.0]])
"""Where the aligned row's session starts: turned 90 deg and 7.6 m away."""


def aligned_session(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph) -> EmbeddingPoseGraph | None:
    """The session moved by MOVE and put back by `align_sessions` without clouds (the node
    images), as `epg update --align` would; None (and why, on stderr) when it is refused."""
    found = align_sessions(move_map(session, MOVE), graph, clouds=False)
    E = found.transform @ MOVE
    print(f"alignment for the aligned row: {found.verdict}, off by {np.linalg.norm(E[:3, 3]):.3f} m at the "
          f"origin, {np.degrees(rotation_angle(E[:3, :3])):.2f} deg; {found.reason}", file=sys.stderr)
    return move_map(move_map(session, MOVE), found.transform) if found.verdict == "known" else None


def redkitchen_half(work: Path, dataset: Path, frames: slice) -> EmbeddingPoseGraph:
    out = work / f"rk-{frames.start}-{frames.stop}.epg"
    if not out.exists():
        build.main([dataset], out, semantic="none", localization="color-histogram", frames=frames, dl=0.2,
                   progress=False)
    return load_map(out)


def rendered_changed(work: Path, seed: int, moved: int, poses: np.ndarray, width: int, height: int,
                     name: str) -> np.ndarray:
    """Depth [n, h, w] of the world with `moved` objects moved, seen from `poses` (rendered in a
    child process: OpenGL there, encoders here; cached in --work)."""
    out = work / f"{name}-truth.npy"
    if not out.exists():
        np.save(work / f"{name}-poses.npy", poses)
        spec = {"seed": seed, "moved": moved, "poses": str(work / f"{name}-poses.npy"), "out": str(out),
                "width": width, "height": height}
        subprocess.run([sys.executable, __file__, "--render", json.dumps(spec)], check=True)
    return np.load(out)


def render(spec: dict[str, Any]) -> None:
    from epg.world.generate import default_intrinsics
    from epg.world.render import Renderer
    from epg.world.scene import build_scene, move_objects

    later, _ = move_objects(build_scene(spec["seed"], 2, True), spec["moved"], spec["seed"])
    with Renderer(later, default_intrinsics(spec["width"], spec["height"])) as renderer:
        np.save(spec["out"], np.stack([renderer.render(T).depth for T in np.load(spec["poses"])]))


def depth_changed(before: np.ndarray, after: np.ndarray) -> bool:
    return float(np.mean(np.abs(before - after) > 0.05)) > CHANGED_PIXELS


def seen_score(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, dataset: Path,
               changed_depth: np.ndarray | None) -> dict[str, Any]:
    """The depth judgement of every map node against the truth (`changed_depth`: each node's
    view in the changed world; None: nothing changed)."""
    truth = [False] * len(graph)
    for i, frame in enumerate(graph.frame_paths if changed_depth is not None else []):
        before = cv2.imread(str(dataset / f"depth/{Path(frame).stem}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        truth[i] = depth_changed(before, changed_depth[i])
    found = seen_changes(graph, session)
    state = {c.node: c.state for c in found}
    flagged = {i for i, s in state.items() if s == "changed"}
    judged = {i for i, s in state.items() if s != "undetermined"}
    true = {i for i, t in enumerate(truth) if t}
    hits = len(flagged & true)
    return {"nodes": len(graph), "truly_changed": len(true), "judged": len(judged),
            "changed_judged": len(true & judged), "flagged": len(flagged), "hits": hits,
            "unchanged": len(judged - flagged), "undetermined": len(graph) - len(judged),
            "precision": round(hits / len(flagged), 3) if flagged else None,
            "recall": round(hits / len(true & judged), 3) if true & judged else None,
            "false_alarms": sorted(flagged - true), "missed": sorted((true & judged) - flagged)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=None, help="where worlds and maps live (reused)")
    parser.add_argument("--moved", type=int, default=4)
    parser.add_argument("--seed", type=int, default=1, help="the generated world's seed")
    parser.add_argument("--worlds-only", action="store_true", help="leave RedKitchen out")
    parser.add_argument("--render", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.render:
        render(json.loads(args.render))
        return
    work = args.work or Path(tempfile.mkdtemp(prefix="epg-changes-"))
    w = f"world-{args.seed}"
    plain, changed = world(work, w, 0, args.seed), world(work, f"{w}m", args.moved, args.seed)
    print(f"load average {os.getloadavg()[0]:.1f}; moved: "
          f"{json.loads((changed / 'world.json').read_text())['moved_objects']}", file=sys.stderr)
    vocabulary = work / f"{w}-vocab.safetensors"
    if not vocabulary.exists():
        vocab.main([plain / "walk1", plain / "walk2"], vocabulary, images=100)
    graph = built(work, f"{w}-walk1", plain / "walk1", vocabulary)
    same = built(work, f"{w}-walk2", plain / "walk2", vocabulary)
    later = built(work, f"{w}m-walk2", changed / "walk2", vocabulary)
    rows = {}
    for depth, how in ((False, "views only"), (True, "depth where it judges")):
        rows |= {f"walk1 map, unchanged walk2 (baseline), {how}":
                 score(graph, same, plain / "walk2", plain / "walk2", depth),
                 f"walk1 map, walk2 with {args.moved} objects moved, {how}":
                 score(graph, later, plain / "walk2", changed / "walk2", depth),
                 f"walk2 map, walk2 again with {args.moved} objects moved, {how}":
                 score(same, later, plain / "walk2", changed / "walk2", depth)}
    print("| session | revisited cells | changed (truth) | flagged | correct | precision | recall |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['revisited']} | {r['truly_changed']} | {r['flagged']} | {r['hits']} | "
              f"{r['precision']} | {r['recall']} |")
    for name, r in rows.items():
        print(f"threshold for {name}: {r['threshold']} at the node's pose, {r['per_cell']} lower per cell "
              f"of pose offset ({r['threshold_source']})")
    meta = json.loads((plain / "world.json").read_text())
    size = (int(meta["width"]), int(meta["height"]))
    truth1 = rendered_changed(work, args.seed, args.moved, graph.poses, *size, f"{w}m-walk1-nodes")
    truth2 = rendered_changed(work, args.seed, args.moved, same.poses, *size, f"{w}m-walk2-nodes")
    seen = {"walk1 map, unchanged walk2 (baseline)": seen_score(graph, same, plain / "walk1", None),
            f"walk1 map, walk2 with {args.moved} objects moved (another route)":
                seen_score(graph, later, plain / "walk1", truth1),
            f"walk2 map, walk2 again with {args.moved} objects moved":
                seen_score(same, later, plain / "walk2", truth2)}
    aligned = aligned_session(graph, later)
    if aligned is not None:
        seen[f"walk1 map, walk2 with {args.moved} objects moved, moved and aligned by its node images"] = \
            seen_score(graph, aligned, plain / "walk1", truth1)
    print("\nseen from the session's depth (every map node):")
    print("| session | map nodes | changed (truth) | judged | changed and judged | flagged | correct | "
          "unchanged | undetermined | precision | recall |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in seen.items():
        print(f"| {name} | {r['nodes']} | {r['truly_changed']} | {r['judged']} | {r['changed_judged']} | "
              f"{r['flagged']} | {r['hits']} | {r['unchanged']} | {r['undetermined']} | {r['precision']} | "
              f"{r['recall']} |")
    print(json.dumps(seen), file=sys.stderr)
    rk = Path(os.environ.get("EPG_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")) / \
        "7scenes-redkitchen"
    if not args.worlds_only and rk.is_dir():
        halves = [redkitchen_half(work, rk, part) for part in (slice(0, 500), slice(500, 1000))]
        r = seen_score(halves[0], halves[1], rk, None)
        print(f"| RedKitchen 0-499 map, 500-999 (nothing changed) | {r['nodes']} | 0 | {r['judged']} | 0 | "
              f"{r['flagged']} | 0 | {r['unchanged']} | {r['undetermined']} | - | - |")


if __name__ == "__main__":
    main()
