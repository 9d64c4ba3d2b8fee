"""Paper Fig. "linear classifier": the linear maneuver probe on rollout features.

    python -m bench.paper_probe [--trials 100] [--train-trajectories 10] [--clusters 4] [--quick]

`da_engine.analysis.probe.run_probe`: expert rollouts of the ID scenario (episode seeds --seed ..
--seed + trials - 1), K-means centres of their masked patch features, patch-to-centre distances, one
LinearSVC per maneuver trained on the first ``--train-trajectories`` episodes and tested on the rest,
centres anchored to their best-matching scene concepts; the PNG is the coefficient heat maps.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from bench.paper_common import Resources, markdown_table, paper_parser, parse, write_report
from da_engine.analysis.probe import ProbeConfig, plot_coefficients, run_probe
from da_engine.world.labels import SCENE_CONCEPTS
from da_engine.world.scenario import ID_SCENARIO

NAME = "paper_probe"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = paper_parser(NAME, __doc__)
    parser.add_argument("--train-trajectories", type=int, default=10)
    parser.add_argument("--clusters", type=int, default=4)
    args = parse(parser, argv, quick_trials=6)
    train = 2 if args.quick and "--train-trajectories" not in args.argv else args.train_trajectories
    if not 1 <= train < args.trials:
        raise ValueError(f"--train-trajectories must be in [1, trials={args.trials}), got {train}")
    started = time.perf_counter()
    model = Resources(args).model()
    config = ProbeConfig(
        clusters=args.clusters,
        train_trajectories=train,
        test_trajectories=args.trials - train,
        horizon_s=args.horizon,
        first_seed=args.seed,
        frame_size=(48, 80) if args.quick else ProbeConfig.frame_size,
    )
    report = run_probe(model, ID_SCENARIO, args.clusters, SCENE_CONCEPTS, seed=args.seed, config=config)
    rows = [
        [f"centre {i}", ", ".join(f"{c} ({s:.3f})" for c, s in zip(names, sims, strict=True))]
        for i, (names, sims) in enumerate(zip(report.cluster_concepts, report.cluster_scores, strict=True))
    ]
    scores = [
        [m, s.test_frames, s.accuracy, s.balanced_accuracy, s.train_accuracy]
        for m, s in report.scores.items()
    ]
    body = "\n".join(
        [
            f"Model `{model.model_id}`, {config.clusters} centres, trained on {len(report.train_episodes)} "
            f"trajectories ({report.train_frames} frames), tested on {len(report.test_episodes)} "
            f"({report.test_frames} frames). Multi-class test accuracy {report.accuracy:.3f}. Paper: "
            '"high accuracy" with centres anchored to cars, road & tree, forests and jungles, campgrounds.',
            "",
            markdown_table(["centre", "best-matching concepts (cosine)"], rows),
            "",
            markdown_table(
                ["maneuver", "test frames", "test accuracy", "balanced accuracy", "train accuracy"], scores
            ),
        ]
    )
    payload = {"model": model.model_id, "config": config.__dict__, "report": report.to_dict()}
    write_report(
        NAME,
        args,
        "Linear maneuver probe",
        body,
        payload,
        started,
        lambda path: plot_coefficients(report, path),
    )
    return payload


if __name__ == "__main__":
    main()
