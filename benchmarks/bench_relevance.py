"""Relevance of present vs absent objects: does "not found" mean something across maps?

    python benchmarks/bench_relevance.py MAP.epg:KIND ... [--k 5]

KIND names the query lists: `redkitchen`, `fox` (7-Scenes RedKitchen, the instant-ngp fox:
present/absent chosen by looking at the node images), or `world:DIR` (a generated world: what
its labels.json says is there is present, everything else absent). For every query the table
prints, among the top-k hits, the best cosine, the best relevance by LERF's recipe with its
generic phrases, and the best relevance by the encoder's own recipe (what `epg query` uses),
then the lowest present / highest absent value per map (a threshold separates them when the
first is above the second) and, over all maps, how many answers each cut gets right.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from epg.encoders.base import RelevanceRecipe
from epg.graph.storage import load_map
from epg.tasks.query import MapSearch

QUERIES = {
    "redkitchen": (
        ["a chair", "a dining table", "a coffee mug", "a game controller", "a television",
         "a plastic box", "a kitchen cabinet"],
        ["a red backpack", "a bicycle", "a dog", "a bed", "a piano", "a car", "a guitar",
         "an umbrella", "a banana", "a sofa", "a fox"]),
    "fox": (
        ["a fox", "a red fox", "a picture frame"],
        ["a chair", "a red backpack", "a car", "a laptop", "a banana", "a bicycle", "a kettle",
         "a coffee machine", "a television"]),
}
WORLD_ABSENT_EXTRA = ["a red backpack", "a bicycle", "a car", "a guitar", "a kettle", "a laptop"]
WORLD_NAMES = {"table": "a table", "chair": "a chair", "sofa": "a sofa", "shelf": "a shelf",
               "book": "a book", "cabinet": "a cabinet", "bed": "a bed", "plant": "a potted plant",
               "rug": "a rug", "picture:cat": "a cat", "picture:astronaut": "an astronaut",
               "picture:coffee": "a cup of coffee", "picture:rocket": "a rocket",
               "picture:horse": "a horse", "picture:moon": "the moon", "picture:coins": "coins",
               "picture:cameraman": "a cameraman"}


def world_queries(root: Path) -> tuple[list[str], list[str]]:
    labels = json.loads((root / "labels.json").read_text())
    there = {o["label"] for o in labels["objects"]}
    present = [q for name, q in WORLD_NAMES.items() if name in there]
    absent = [q for name, q in WORLD_NAMES.items() if name not in there] + WORLD_ABSENT_EXTRA
    return present, absent


def accuracy(present: list[float], absent: list[float], threshold: float) -> str:
    hits = sum(v >= threshold for v in present) + sum(v < threshold for v in absent)
    return f"{hits}/{len(present) + len(absent)}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("maps", nargs="+", metavar="MAP.epg:KIND")
    parser.add_argument("--k", type=int, default=5)
    args = parser.parse_args()
    lerf = RelevanceRecipe()
    totals: dict[str, dict[bool, list[float]]] = {n: {True: [], False: []} for n in ("cos", "lerf", "own")}
    for spec in args.maps:
        path, kind = spec.split(":", 1)
        present, absent = (world_queries(Path(kind[len("world:"):])) if kind.startswith("world:")
                           else QUERIES[kind])
        search = MapSearch(load_map(path))
        encoder = search.encoder("semantic")
        recipe = search.relevance_recipe
        generic = encoder.encode_text(list(lerf.canonical))
        print(f"\n{path} ({kind}): {len(search.graph)} nodes, encoder {encoder.name} "
              f"(T {recipe.temperature:g}, margin {recipe.margin:g}, threshold {recipe.threshold:g})")
        print("| query | there | best cosine | LERF generic phrases | epg relevance | found |")
        print("|---|---|---|---|---|---|")
        values: dict[str, dict[bool, list[float]]] = {n: {True: [], False: []} for n in totals}
        for there, queries in ((True, present), (False, absent)):
            for q in queries:
                answer = search.answer(q, args.k)
                nodes = [h.node for h in answer.hits]
                scores = np.array([h.score for h in answer.hits])
                emb = search.graph.embedding("semantic")[nodes].astype(np.float32)
                row = {"cos": float(scores.max()),
                       "lerf": float(lerf.relevance(scores, emb @ generic.T).max()),
                       "own": answer.best_relevance}
                for name, v in row.items():
                    values[name][there].append(v)
                    totals[name][there].append(v)
                print(f"| {q} | {'yes' if there else 'no'} | {row['cos']:.3f} | {row['lerf']:.3f} | "
                      f"{row['own']:.3f} | {'yes' if answer.found else 'no'} |")
        print("| lowest present / highest absent | | " + " | ".join(
            f"{min(values[n][True]):.3f} / {max(values[n][False]):.3f}" for n in ("cos", "lerf", "own"))
            + f" | {accuracy(values['own'][True], values['own'][False], recipe.threshold)} right |")
    print("\nall maps: right answers (present found, absent not found) at each cut")
    for name, label in (("cos", "best cosine"), ("lerf", "LERF generic phrases"), ("own", "epg relevance")):
        cuts = sorted(set(np.round(totals[name][True] + totals[name][False], 3)))
        best = max(cuts, key=lambda t: sum(v >= t for v in totals[name][True])
                   + sum(v < t for v in totals[name][False]))
        at_half = accuracy(totals[name][True], totals[name][False], 0.5) if name != "cos" else "-"
        print(f"  {label:<22} at 0.5: {at_half:>6}; best single cut {best:.3f}: "
              f"{accuracy(totals[name][True], totals[name][False], best)}")


if __name__ == "__main__":
    main()
