"""Paper Table III: debugging with concept subsets ("describe the scene only by these concepts").

    python -m bench.paper_debug [--trials 100] [--policy ours=DIR] [--quick]

Every patch becomes the text feature of its best match within a subset (`SubsetTransform`). Rows: the
paper's nested sets ({car, road, tree, sky}, + {car and road, dark}, + {car exterior parts}), then every
leave-one-out of the largest set, so `paired_effects` (mean change in score when a concept joins a
scored subset that lacks it) says which concepts carry the decisions. Failure-at-maneuver = failed
trials at that maneuver / trials.
Scenario: ID.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.paper_common import (
    PAPER_DEBUG,
    Checkpoint,
    Resources,
    fmt,
    markdown_table,
    paper_parser,
    parse,
    summary_of,
    write_report,
)
from da_engine.analysis.subsets import paired_effects
from da_engine.evaluate import MANEUVERS
from da_engine.latent import SubsetTransform
from da_engine.world.scenario import ID_SCENARIO

NAME = "paper_debug"
# The paper's rows as our concept strings, each adding to the one before.
NESTED: dict[str, tuple[str, ...]] = {
    "car, road, tree, sky": ("car", "road", "tree", "sky"),
    "+ car & road, dark": ("car", "road", "tree", "sky", "car and road", "dark"),
    "+ car exterior parts": ("car", "road", "tree", "sky", "car and road", "dark", "car exterior parts"),
}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse(paper_parser(NAME, __doc__), argv)
    started = time.perf_counter()
    resources, checkpoint = Resources(args), Checkpoint(NAME, args)
    pool = NESTED["+ car exterior parts"]
    bank = resources.bank(pool)
    subsets: dict[str, tuple[str, ...] | None] = {"image features": None, **NESTED}
    for concept in pool:  # leave-one-outs not already a nested row
        rest = tuple(x for x in pool if x != concept)
        if rest not in subsets.values():
            subsets[f"without {concept}"] = rest
    cells = {
        name: checkpoint.get(
            name,
            lambda s=subset: summary_of(
                resources.evaluate("ours", [ID_SCENARIO], None if s is None else SubsetTransform(bank, s))
            ),
        )
        for name, subset in subsets.items()
    }
    rows = []
    for name in subsets:
        failures = cells[name]["failures_by_maneuver"]
        paper = PAPER_DEBUG.get(name, {})
        rows.append(
            [
                name,
                cells[name]["soft_success"],
                paper.get("soft_success"),
                *[f"{failures.get(m, 0) / args.trials:.3f} ({fmt(paper.get(m))})" for m in MANEUVERS],
            ]
        )
    scored = [(subset, cells[name]["soft_success"]) for name, subset in subsets.items() if subset is not None]
    effects = paired_effects(scored, pool)
    ranked = sorted(effects.items(), key=lambda kv: -(kv[1] if kv[1] is not None else -1e9))
    body = "\n".join(
        [
            markdown_table(
                ["concepts", "soft success", "paper", *[f"failed at {m} (paper)" for m in MANEUVERS]], rows
            ),
            "",
            "Effect of each concept (mean change in soft success when it joins a subset above that "
            "lacks it), largest first:",
            "",
            markdown_table(["concept", "effect"], [[c, e] for c, e in ranked]),
        ]
    )

    def plot(path: Path) -> None:
        import matplotlib.pyplot as plt

        figure, ax = plt.subplots(figsize=(6, 3.2))
        ax.barh([c for c, _ in ranked][::-1], [e or 0.0 for _, e in ranked][::-1])
        ax.set_xlabel("effect on soft success (paired)")
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)

    payload = {
        "subsets": {name: list(s) if s is not None else None for name, s in subsets.items()},
        "cells": cells,
        "effects": effects,
        "paper": PAPER_DEBUG,
        "policies": resources.provenance(),
    }
    write_report(NAME, args, "Paper Table III — debugging with concept subsets", body, payload, started, plot)
    return payload


if __name__ == "__main__":
    main()
