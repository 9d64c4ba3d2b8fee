"""Paper Table II: cross-modality, `ours` trained on image features, deployed on text features.

    python -m bench.paper_cross_modal [--trials 100] [--policy ours=DIR] [--quick]

Every patch whose best similarity to a concept of `SCENE_CONCEPTS` is >= the threshold is replaced by
that concept's text feature (`CrossModalTransform`); null replaces every patch, inf none. Besides the
paper's thresholds, the sweep adds thresholds at quantiles of the deployed model's own best-match
similarity (measured on calibration frames rendered from seeds outside the evaluation range), so the
sweep spans "replace 90 % of patches" to "replace 10 %" whatever that model's similarity scale is; each
row reports the fraction of patches it replaces. Target at null: >= 0.70 (paper 0.657). Scenario: ID.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from bench.paper_common import (
    PAPER_CROSS_MODAL,
    Checkpoint,
    Resources,
    fmt,
    markdown_table,
    paper_parser,
    parse,
    summary_of,
    write_report,
)
from da_engine.latent import CrossModalTransform, match
from da_engine.world.frames import sample_frames
from da_engine.world.labels import SCENE_CONCEPTS
from da_engine.world.scenario import ID_SCENARIO

NAME = "paper_cross_modal"
CALIBRATION_SEED = 5_000_000  # frames for the similarity scale: outside training, validation, evaluation
REPLACED_QUANTILES = (0.9, 0.75, 0.5, 0.25, 0.1)  # fractions of patches the model-scale thresholds replace


def label(threshold: float | None) -> str:
    return "null" if threshold is None else ("inf" if math.isinf(threshold) else f"{threshold:.4g}")


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse(paper_parser(NAME, __doc__), argv)
    started = time.perf_counter()
    resources, checkpoint = Resources(args), Checkpoint(NAME, args)
    loaded, featurizer = resources.policy("ours")
    bank = resources.bank(SCENE_CONCEPTS)
    height, width = loaded.frame_size
    frames = sample_frames(
        [ID_SCENARIO], n=4 if args.quick else 32, seed=CALIBRATION_SEED, height=height, width=width
    )
    with torch.inference_mode():
        best = match(featurizer(frames.rgb), bank).similarity.flatten()
    model_scale = [float(torch.quantile(best, 1 - q)) for q in REPLACED_QUANTILES]
    thresholds: list[float | None] = [
        None,
        *sorted({*[t for t in PAPER_CROSS_MODAL if t is not None], *model_scale}),
    ]

    def replaced_fraction(threshold: float | None) -> float:
        return 1.0 if threshold is None else float((best >= threshold).float().mean())

    rows, cells = [], {}
    for threshold in thresholds:
        cells[label(threshold)] = checkpoint.get(
            f"ours/{label(threshold)}",
            lambda t=threshold: summary_of(
                resources.evaluate("ours", [ID_SCENARIO], CrossModalTransform(bank, t))
            ),
        )
    for threshold in thresholds:
        cell = cells[label(threshold)]
        paper = PAPER_CROSS_MODAL.get(threshold)
        source = "model quantile" if threshold in model_scale else ("paper" if paper is not None else "")
        rows.append([label(threshold), source, replaced_fraction(threshold), cell["soft_success"], paper])
    at_null = cells["null"]["soft_success"]
    body = "\n".join(
        [
            f"Concept bank: {len(bank)} scene concepts ({', '.join(bank.texts)}). Best-match similarity on "
            f"{len(frames)} ID calibration frames: min {best.min():.3f}, median {best.median():.3f}, "
            f"max {best.max():.3f}.",
            "",
            markdown_table(["threshold", "from", "patches replaced", "soft success", "paper"], rows),
            "",
            "Target at null >= 0.70 (paper 0.657): "
            f"{'met' if at_null >= 0.70 else '**MISSED**'} ({fmt(at_null)}).",
        ]
    )

    def plot(path: Path) -> None:
        import matplotlib.pyplot as plt

        figure, ax = plt.subplots(figsize=(5, 3.4))
        ax.plot([r[2] for r in rows], [r[3] for r in rows], "o-", label="ours (measured)")
        ax.set_xlabel("fraction of patches replaced by text features")
        ax.set_ylabel("soft success")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=8)
        figure.tight_layout()
        figure.savefig(path, dpi=110)
        plt.close(figure)

    payload = {
        "concepts": list(bank.texts),
        "similarity": {"quantiles": dict(zip(map(str, REPLACED_QUANTILES), model_scale, strict=True))},
        "rows": [
            dict(zip(["threshold", "from", "replaced", "soft_success", "paper"], r, strict=True))
            for r in rows
        ],
        "cells": cells,
        "target_null": {"target": 0.70, "measured": at_null, "met": at_null >= 0.70},
        "policies": resources.provenance(),
        "calibration": {"seed": CALIBRATION_SEED, "frames": len(frames)},
    }
    write_report(NAME, args, "Paper Table II — cross-modality", body, payload, started, plot)
    return payload


if __name__ == "__main__":
    main()
