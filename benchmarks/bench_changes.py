"""Places that stay current (`epg update`): are the cells whose view changed found, and only them?

    python benchmarks/bench_changes.py [--work DIR] [--moved 4] [--seed 1]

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
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map
from epg.mapping import build, vocab
from epg.mapping.revisit import update_map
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


def score(graph: EmbeddingPoseGraph, session: EmbeddingPoseGraph, before: Path, after: Path
          ) -> dict[str, Any]:
    node_of = {tuple(k): i for i, k in enumerate(graph.keys.tolist())}
    revisits = [(j, tuple(k)) for j, k in enumerate(session.keys.tolist()) if tuple(k) in node_of]
    truth = {key for j, key in revisits if view_changed(before, after, session.frame_paths[j])}
    updated, report = update_map(graph, session, 1.0)
    found = {tuple(updated.keys[i].tolist()) for i in report.changed}
    hits = len(found & truth)
    return {"revisited": len(revisits), "truly_changed": len(truth), "flagged": len(found), "hits": hits,
            "precision": round(hits / len(found), 3) if found else None,
            "recall": round(hits / len(truth), 3) if truth else None,
            "threshold": round(report.threshold, 4), "per_cell": round(report.threshold_per_cell, 4),
            "threshold_source": report.threshold_source}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=None, help="where worlds and maps live (reused)")
    parser.add_argument("--moved", type=int, default=4)
    parser.add_argument("--seed", type=int, default=1, help="the generated world's seed")
    args = parser.parse_args()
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
    rows = {"walk1 map, unchanged walk2 (baseline)": score(graph, same, plain / "walk2", plain / "walk2"),
            f"walk1 map, walk2 with {args.moved} objects moved": score(graph, later, plain / "walk2",
                                                                       changed / "walk2"),
            f"walk2 map, walk2 again with {args.moved} objects moved": score(same, later, plain / "walk2",
                                                                             changed / "walk2")}
    print("| session | revisited cells | changed (truth) | flagged | correct | precision | recall |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['revisited']} | {r['truly_changed']} | {r['flagged']} | {r['hits']} | "
              f"{r['precision']} | {r['recall']} |")
    for name, r in rows.items():
        print(f"threshold for {name}: {r['threshold']} at the node's pose, {r['per_cell']} lower per cell "
              f"of pose offset ({r['threshold_source']})")


if __name__ == "__main__":
    main()
