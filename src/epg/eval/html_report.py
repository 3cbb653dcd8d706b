"""`epg eval reloc --report out.html`: the table, PR curves by confidence and error CDFs per
method, in one self-contained page (plots embedded as PNG data URIs, no network needed)."""

from __future__ import annotations

import base64
import io
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from epg.eval.reloc import EvalReport, QueryRow, precision_coverage
from epg.viz.report import Report

if TYPE_CHECKING:
    from epg.eval.seeds import SeedsReport


def _png_uri(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def _by_method(rows: list[QueryRow]) -> dict[str, list[QueryRow]]:
    out: dict[str, list[QueryRow]] = {}
    for r in rows:
        out.setdefault(r.method, []).append(r)
    return out


def pr_figure(rows: list[QueryRow], key: str) -> str:
    """Precision against coverage by confidence, one curve per method, as a data URI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.4, 4.0), dpi=100)
    for method, mine in _by_method(rows).items():
        ax.plot(*precision_coverage(mine, key), label=method)
    ax.set(xlabel="queries kept, most confident first (%)", ylabel=f"precision, {key} (%)",
           ylim=(0, 102), title=f"precision by confidence ({key})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png_uri(fig)


def cdf_figure(rows: list[QueryRow], attribute: str, unit: str, limit: float | None) -> str:
    """Cumulative distribution of a per-query error of the top estimate, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.4, 4.0), dpi=100)
    for method, mine in _by_method(rows).items():
        err = np.sort([getattr(r, attribute) for r in mine])
        err = err[np.isfinite(err)]
        if len(err):
            ax.step(err, 100 * np.arange(1, len(err) + 1) / len(mine), where="post", label=method)
    ax.set(xlabel=f"{attribute.replace('_', ' ')} ({unit})", ylabel="queries (%)", ylim=(0, 102),
           title=f"{attribute.split('_')[1]} error CDF")
    if limit is not None:
        ax.set_xlim(0, limit)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _png_uri(fig)


def add_markdown(report: Report, text: str) -> None:
    """Paragraphs and pipe tables of `text` (what `markdown()` prints) as HTML."""
    table: list[list[str]] = []

    def flush() -> None:
        if table:
            report.table(list(table[0]), [list[object](r) for r in table[1:]
                                          if not all(set(c) <= {"-"} for c in r)])
            table.clear()

    for line in text.splitlines():
        if line.startswith("|"):
            table.append([c.strip() for c in line.strip().strip("|").split("|")])
            continue
        flush()
        if line.strip():
            report.paragraph(line)
    flush()


def write_report(result: EvalReport | SeedsReport, path: str | Path) -> Path:
    """One HTML page: the table, PR curves by confidence and error CDFs per method."""
    reports = [result] if isinstance(result, EvalReport) else result.reports
    protocol = reports[0].protocol if reports else None
    name = protocol.name if protocol else "?"
    page = Report(f"epg eval reloc: {name}")
    page.heading("Table")
    add_markdown(page, result.markdown())
    rows = [r for rep in reports for r in rep.rows]
    page.heading("Precision by confidence")
    page.paragraph("How far a robot can trust an estimate when it acts only above a confidence: "
                   "queries sorted by the method's confidence, precision of the kept ones.")
    page.figures([(pr_figure(rows, "coarse@1"), "coarse R@1"), (pr_figure(rows, "fine@1"), "fine R@1")],
                 wide=True)
    page.heading("Error of the top estimate")
    t = protocol.thresholds if protocol else None
    page.figures([(cdf_figure(rows, "error_m", "m", 4 * t.coarse_m if t else None), "position error"),
                  (cdf_figure(rows, "error_deg", "deg", 90.0), "angle error")], wide=True)
    if len(reports) > 1:
        page.heading("Per world")
        for seed, rep in zip(getattr(result, "seeds", []), reports, strict=False):
            page.paragraph(f"seed {seed}")
            add_markdown(page, rep.markdown())
    return page.write(path)
