"""Paper Table I: OOD generalisation, the 15 paper scenarios x {no_fm, mf, ivit, ours}.

    python -m bench.paper_ood [--trials 100] [--methods ours no_fm] [--policy ours=DIR] [--quick]

Targets: `ours` ID >= 0.98; `ours` mean over the 14 OOD rows >= 0.90 (paper 0.842) and >= 0.20 above
`no_fm`. Cells (method, row) are checkpointed, ID rows first, so a killed run resumes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.paper_common import (
    METHODS,
    PAPER_OOD,
    Checkpoint,
    Resources,
    fmt,
    markdown_table,
    ood_rows,
    paper_parser,
    parse,
    sum_counts,
    summary_of,
    write_report,
)
from da_engine.evaluate import bootstrap_interval
from da_engine.world.scenario import PAPER_SCENARIOS, ood_summary

NAME = "paper_ood"


def targets(summary: dict[str, dict[str, Any]]) -> list[tuple[str, bool | None, str]]:
    """(target, met or None when not measurable, the numbers) for the issue's three targets."""
    ours, no_fm = summary.get("ours", {}), summary.get("no_fm", {})
    rows = []
    id_ = ours.get("ID")
    rows.append(("ours ID >= 0.98", None if id_ is None else id_ >= 0.98, fmt(id_)))
    ood = ours.get("OOD")
    rows.append(("ours OOD mean >= 0.90", None if ood is None else ood >= 0.90, fmt(ood)))
    base = no_fm.get("OOD")
    gap = None if ood is None or base is None else ood - base
    rows.append(("ours OOD - no_fm OOD >= 0.20", None if gap is None else gap >= 0.20, fmt(gap)))
    return rows


def intervals(cells: dict[str, dict[str, Any]]) -> dict[str, list[float]] | None:
    """95 % bootstrap intervals of ID and of the mean over the OOD rows present, each row's trials
    resampled on their own; None when a cell was checkpointed without per-trial scores."""
    trials = {row: cell.get("per_trial_soft_success") for row, cell in cells.items()}
    if any(t is None for t in trials.values()):
        return None
    by_row = {
        row: np.concatenate([np.asarray(t, dtype=np.float64) for t in ts]) for row, ts in trials.items()
    }
    out: dict[str, list[float]] = {}
    if "ID" in by_row:
        out["ID"] = list(bootstrap_interval([by_row["ID"]]))
    ood = [t for row, t in by_row.items() if row != "ID"]
    if ood:
        out["OOD"] = list(bootstrap_interval(ood))
    return out


def describe_intervals(spread: dict[str, list[float]] | None) -> str:
    if spread is None:
        return "not available (cells resumed from a checkpoint without per-trial scores)"
    names = {"ID": "ID", "OOD": "mean OOD"}
    return ", ".join(f"{names[key]} {low:.3f}-{high:.3f}" for key, (low, high) in spread.items())


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = paper_parser(NAME, __doc__)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    args = parse(parser, argv)
    started = time.perf_counter()
    resources, checkpoint = Resources(args), Checkpoint(NAME, args)
    methods = [m for m in args.methods if resources.available(m)]
    missing = [m for m in args.methods if m not in methods]
    rows = ood_rows(args.quick)
    cells: dict[str, dict[str, Any]] = {m: {} for m in methods}
    # ID row of every method first: the headline numbers exist early in a long run.
    for row in rows:
        for method in methods:
            cells[method][row] = checkpoint.get(
                f"{method}/{row}",
                lambda m=method, r=row: summary_of(resources.evaluate(m, [PAPER_SCENARIOS[r]])),
            )
    scores = {m: {r: cells[m][r]["soft_success"] for r in rows} for m in methods}
    summary = {m: ood_summary(scores[m]) for m in methods}
    headers = ["row", "scenario", *[f"{m} (paper)" for m in methods]]
    table = [
        [
            row,
            PAPER_SCENARIOS[row].code,
            *[f"{scores[m][row]:.3f} ({PAPER_OOD[m][row]:.2f})" for m in methods],
        ]
        for row in rows
    ]
    paper_summary = {m: ood_summary(PAPER_OOD[m]) for m in methods}
    for key in ("ID", "OOD", "rural", "urban"):
        label = {"OOD": "mean OOD", "rural": "rural OOD", "urban": "urban OOD"}.get(key, key)
        table.append(
            [f"**{label}**", "", *[f"{fmt(summary[m][key])} ({fmt(paper_summary[m][key])})" for m in methods]]
        )
    checks = targets(summary)
    spread = {m: intervals(cells[m]) for m in methods}
    spread_line = "; ".join(f"{m}: {describe_intervals(spread[m])}" for m in methods)
    body = "\n".join(
        [
            "Soft success per scenario (paper's value in brackets).",
            "",
            markdown_table(headers, table),
            "",
            f"95 % bootstrap intervals (each row's trials resampled on their own): {spread_line}.",
            "",
            "Failures by maneuver (all rows): "
            + "; ".join(
                f"{m}: {sum_counts([cells[m][r]['failures_by_maneuver'] for r in rows])}" for m in methods
            ),
            "",
            markdown_table(
                ["target", "met", "measured"],
                [[t, {True: "yes", False: "**MISSED**", None: "not measured"}[ok], v] for t, ok, v in checks],
            ),
            "",
            f"Missing policies (not shipped / not given): {', '.join(missing) or 'none'}.",
        ]
    )

    def plot(path: Path) -> None:
        import matplotlib.pyplot as plt

        figure, ax = plt.subplots(figsize=(11, 3.6))
        width = 0.8 / max(1, len(methods))
        for i, method in enumerate(methods):
            ax.bar(np.arange(len(rows)) + i * width, [scores[method][r] for r in rows], width, label=method)
        ax.set_xticks(np.arange(len(rows)) + 0.4 - width / 2, rows, rotation=45, fontsize=8)
        ax.set_ylabel("soft success")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=8, ncols=4)
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)

    payload = {
        "rows": rows,
        "soft_success": scores,
        "summary": summary,
        "intervals_95": spread,
        "paper": {"rows": PAPER_OOD, "summary": paper_summary},
        "targets": [{"target": t, "met": ok, "measured": v} for t, ok, v in checks],
        "cells": cells,
        "missing_methods": missing,
        "policies": resources.provenance(),
    }
    write_report(
        NAME, args, "Paper Table I — OOD generalisation", body, payload, started, plot if methods else None
    )
    return payload


if __name__ == "__main__":
    main()
