"""The paper's real-car obstacle table, in simulation: crashes out of 10 per obstacle, no_fm vs ours.

    python -m bench.paper_obstacles [--trials 10] [--policy ours=DIR --policy no_fm=DIR] [--quick]

Rows are `REAL_CAR_SCENARIOS` (the ID road with a pedestrian, roadblock, cone, chair or toy house in
the lane, none seen in training). A crash is a trial whose first failure is a collision; the other
failures (leaving the lane, heading) are reported beside it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.paper_common import (
    PAPER_OBSTACLES,
    Checkpoint,
    Resources,
    markdown_table,
    paper_parser,
    parse,
    summary_of,
    write_report,
)
from da_engine.world.scenario import REAL_CAR_SCENARIOS

NAME = "paper_obstacles"
METHODS = ("no_fm", "ours")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse(paper_parser(NAME, __doc__, trials=10), argv, quick_trials=2)
    started = time.perf_counter()
    resources, checkpoint = Resources(args), Checkpoint(NAME, args)
    obstacles = list(REAL_CAR_SCENARIOS)[:2] if args.quick else list(REAL_CAR_SCENARIOS)
    cells = {
        m: {
            o: checkpoint.get(
                f"{m}/{o}", lambda m=m, o=o: summary_of(resources.evaluate(m, [REAL_CAR_SCENARIOS[o]]))
            )
            for o in obstacles
        }
        for m in METHODS
    }
    crashes = {
        m: {o: cells[m][o]["failures_by_reason"].get("collision", 0) for o in obstacles} for m in METHODS
    }
    rows = [
        [
            m,
            *[
                f"{crashes[m][o]}/{args.trials} ({PAPER_OBSTACLES[m][o]}/10), "
                f"other failures {sum(cells[m][o]['failures_by_reason'].values()) - crashes[m][o]}"
                for o in obstacles
            ],
        ]
        for m in METHODS
    ]
    body = "\n".join(
        [
            "Crashes (collisions) per obstacle, paper's real-car count in brackets; soft success per cell in "
            "the JSON.",
            "",
            markdown_table(["method", *obstacles], rows),
        ]
    )

    def plot(path: Path) -> None:
        import matplotlib.pyplot as plt
        import numpy as np

        figure, ax = plt.subplots(figsize=(6, 3))
        for i, m in enumerate(METHODS):
            ax.bar(np.arange(len(obstacles)) + 0.4 * i, [crashes[m][o] for o in obstacles], 0.4, label=m)
        ax.set_xticks(np.arange(len(obstacles)) + 0.2, obstacles)
        ax.set_ylabel(f"crashes / {args.trials}")
        ax.legend(fontsize=8)
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)

    payload = {
        "obstacles": obstacles,
        "crashes": crashes,
        "cells": cells,
        "paper": PAPER_OBSTACLES,
        "policies": resources.provenance(),
    }
    write_report(NAME, args, "Real-car obstacle table, in simulation", body, payload, started, plot)
    return payload


if __name__ == "__main__":
    main()
