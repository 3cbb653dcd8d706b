"""`epg eval reloc --protocol world --seeds N`: one protocol on N generated worlds.

A single generated world gives one draw of the layout, the textures and the walks; the spread
of a figure over worlds says how much of a difference between methods is the world and how
much the method. Each world is generated (seeds 0..N-1, the protocol's `generate` settings),
evaluated on its own, and every figure is reported as mean, standard deviation, min and max
over the worlds, beside the recall of all queries pooled with its Wilson interval.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from epg.errors import EpgError
from epg.eval.protocol import Protocol
from epg.eval.recall import wilson_interval
from epg.eval.reloc import (
    RECALLS,
    EvalOptions,
    EvalReport,
    MethodResult,
    VerdictShares,
    evaluate,
    verdict_table,
)
from epg.tasks.verdict import STATES

FIGURES = (*RECALLS, "median_error_m", "median_error_deg")
"""MethodResult fields summarised over the worlds."""
VERDICT_FIGURES = {f"{where}{state}_rate": (f"{where}verdicts", state)
                   for where in ("", "foreign_") for state in STATES}
"""Verdict shares summarised over the worlds: figure -> (MethodResult field, state)."""


def verdict_rate(result: MethodResult, field_name: str, state: str) -> float | None:
    shares: VerdictShares | None = getattr(result, field_name)
    return None if shares is None else shares.share(state).rate


def pooled_verdicts(results: list[MethodResult], field_name: str) -> VerdictShares | None:
    """The verdict shares of every world's queries together."""
    counts = dict.fromkeys(STATES, 0)
    for shares in (getattr(r, field_name) for r in results):
        if shares is not None:
            for state in STATES:
                counts[state] += shares.share(state).count
    return VerdictShares.from_counts(counts)


def spread(values: list[float | None]) -> dict[str, float] | None:
    """Mean, sample standard deviation, min and max (None when there is no value)."""
    v = np.array([x for x in values if x is not None], dtype=np.float64)
    if not v.size:
        return None
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "worlds": int(v.size)}


@dataclass
class SeedsReport:
    """The per-world reports of one protocol and their summary per method and figure."""

    protocol: Protocol
    seeds: list[int]
    reports: list[EvalReport]

    @property
    def method_names(self) -> list[str]:
        return [m.method for m in self.reports[0].methods] if self.reports else []

    def summary(self) -> list[dict[str, Any]]:
        out = []
        for name in self.method_names:
            mine = [next(m for m in r.methods if m.method == name) for r in self.reports]
            n = sum(m.queries for m in mine)
            row: dict[str, Any] = {"method": name, "queries": n,
                                   "queries_per_world": [m.queries for m in mine]}
            for fig in FIGURES:  # a world without queries has no figures, not zeros
                row[fig] = spread([getattr(m, fig) for m in mine if m.queries])
            for fig, (field_name, state) in VERDICT_FIGURES.items():
                row[fig] = spread([verdict_rate(m, field_name, state) for m in mine if m.queries])
            row["pooled_verdicts"] = pooled_verdicts(mine, "verdicts")
            row["pooled_foreign_verdicts"] = pooled_verdicts(mine, "foreign_verdicts")
            for fig in RECALLS:
                hits = sum(round(getattr(m, fig) * m.queries / 100) for m in mine)
                row[f"pooled_{fig}"] = 100.0 * hits / n if n else 0.0
                row[f"pooled_{fig}_ci"] = list(wilson_interval(hits, n))
            out.append(row)
        return out

    def to_json(self) -> dict[str, Any]:
        methods = [{k: asdict(v) if isinstance(v, VerdictShares) else v for k, v in row.items()}
                   for row in self.summary()]
        return {"protocol": self.protocol.name, "seeds": self.seeds, "generate": self.protocol.generate,
                "methods": methods, "per_world": [r.to_json() for r in self.reports]}

    def markdown(self) -> str:
        queries = [r.queries for r in self.reports]
        lines = [f"Re-localization on {self.protocol.name}, {len(self.seeds)} generated worlds (seeds "
                 f"{', '.join(map(str, self.seeds))}; {sum(queries)} queries, {min(queries)}-{max(queries)} "
                 "per world). Each figure: mean ± standard deviation over the worlds; pooled: all "
                 "queries together with the 95 % Wilson interval.", "",
                 "| method | n | coarse R@1 | coarse R@5 | fine R@1 | fine R@5 | pooled coarse R@1 | "
                 "pooled fine R@1 | median error | known | unknown (foreign) |",
                 "|---|---|---|---|---|---|---|---|---|---|---|"]
        summary = self.summary()

        def ms(fig: dict[str, float] | None, digits: int = 1) -> str:
            return "-" if fig is None else f"{fig['mean']:.{digits}f} ± {fig['std']:.{digits}f}"

        for row in summary:
            pooled = [f"{row[f'pooled_{k}']:.1f} [{row[f'pooled_{k}_ci'][0]:.1f}, "
                      f"{row[f'pooled_{k}_ci'][1]:.1f}]" for k in ("coarse_r1", "fine_r1")]
            error = ("-" if row["median_error_m"] is None else
                     f"{ms(row['median_error_m'], 2)} m, {ms(row['median_error_deg'])} deg")
            lines.append(f"| {row['method']} | {row['queries']} | "
                         + " | ".join(ms(row[k]) for k in RECALLS)
                         + f" | {pooled[0]} | {pooled[1]} | {error} | {ms(row['known_rate'])} | "
                         f"{ms(row['foreign_unknown_rate'])} |")
        table = verdict_table([(r["method"], r["pooled_verdicts"], r["pooled_foreign_verdicts"])
                               for r in summary])
        if table:
            lines += ["", "Pooled over the worlds' queries (known / unknown columns above: each world's "
                      "share of all its queries, mean ± sd)."] + table
        return "\n".join(lines)


MAX_SEEDS = 1000
"""Generated worlds one `--seeds` run may ask for (each is generated and evaluated in turn)."""


def evaluate_seeds(protocol: Protocol, options: EvalOptions, seeds: int, worlds_dir: Path | None = None,
                   progress: bool = True, log: Callable[[str], None] = lambda _m: None) -> SeedsReport:
    """Generate `seeds` worlds (kept under `worlds_dir/seed-K`, reused when already there; a
    temporary folder otherwise) and evaluate the protocol on each."""
    from epg.world.generate import generate_world

    if protocol.generate is None:
        raise EpgError(f"--seeds needs a protocol on generated worlds ('{protocol.name}' has no "
                       "'generate' settings; the built-in one is 'world')")
    if not 1 <= seeds <= MAX_SEEDS:
        raise EpgError(f"--seeds must be between 1 and {MAX_SEEDS}, got {seeds}")
    with tempfile.TemporaryDirectory(prefix="epg-worlds-") as scratch:
        base = Path(worlds_dir) if worlds_dir is not None else Path(scratch)
        base.mkdir(parents=True, exist_ok=True)
        roots = []
        for seed in range(seeds):
            root = base / f"seed-{seed}"
            if not (root / "world.json").is_file():
                log(f"generating world seed {seed} into {root}")
                generate_world(root, seed=seed, progress=progress, overwrite=root.exists(),
                               **protocol.generate)
            roots.append(root)
        reports = []
        for seed in range(seeds):
            log(f"world seed {seed}")
            reports.append(evaluate(protocol, replace(options, data_root=roots[seed]), progress, log))
    return SeedsReport(protocol, list(range(seeds)), reports)
