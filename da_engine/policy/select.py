"""Closed-loop model selection: drive each checkpoint on the model-selection seeds and compare them.

    python -m da_engine.policy.select CHECKPOINT [CHECKPOINT ...] [--trials 32] [--scenario ROW ... | paper]

Validation loss does not rank policies by how they drive (a policy can fit the labels well and still
never swerve), so candidates are compared in closed loop. The episodes come from `SELECTION_SEEDS`
(inside the validation range): the choice never looks at an evaluation seed, so the paper tables,
which use evaluation seeds, stay honest. Prints one JSON line per checkpoint and scenario, in the order
given; with several paper rows (``--scenario paper``: all 15) one more line per checkpoint sums them up
as Table I does (ID, mean OOD, rural, urban), so a candidate is screened on every row before it meets an
evaluation seed.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

from da_engine.evaluate import SHARDS_HELP, ClosedLoopResult, closed_loop
from da_engine.latent import transform_from_spec
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.featurizers import Featurizer, LatentTransform
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.seeds import SELECTION_SEEDS
from da_engine.runtime import configure_cpu
from da_engine.world.scenario import PAPER_SCENARIOS, as_scenario, ood_summary, paper_label


def drive_selection_episodes(
    checkpoint: str,
    scenario: str,
    trials: int,
    record: bool = False,
    latent: str | None = None,
    shards: int = 1,
) -> ClosedLoopResult:
    """One checkpoint in closed loop on the first ``trials`` model-selection seeds of ``scenario``;
    ``latent``: a latent transform's config (JSON file or inline JSON) applied to every frame;
    ``shards``: `closed_loop`'s."""
    loaded = load_policy(checkpoint)
    model = None
    if loaded.manifest.get("model_id"):
        from da_engine.models import load_model

        model = load_model(loaded.manifest["model_id"])
    featurizer = loaded.featurizer(model)
    transform = None if latent is None else transform_from_spec(latent, model, "--latent")[0]
    return drive_on_selection_seeds(
        loaded.policy,
        featurizer,
        scenario,
        trials,
        loaded.frame_size,
        latent_transform=transform,
        record=record,
        shards=shards,
    )


def drive_on_selection_seeds(
    policy: DrivingPolicy,
    featurizer: Featurizer,
    scenario: str,
    trials: int,
    frame_size: tuple[int, int],
    *,
    latent_transform: LatentTransform | None = None,
    record: bool = False,
    shards: int = 1,
) -> ClosedLoopResult:
    """A policy object (e.g. one an experiment changed in memory) on the model-selection seeds."""
    return closed_loop(
        policy,
        featurizer,
        [scenario],
        trials,
        latent_transform=latent_transform,
        seed=SELECTION_SEEDS.start,
        frame_size=frame_size,
        model_selection=True,
        record=record,
        shards=shards,
        shard_workers="processes",
    )


def select(
    checkpoint: str, scenario: str, trials: int, latent: str | None = None, shards: int = 1
) -> dict[str, Any]:
    """Closed-loop soft success of one checkpoint on the first ``trials`` model-selection seeds."""
    result = drive_selection_episodes(checkpoint, scenario, trials, latent=latent, shards=shards)
    (run,) = result.scenarios
    return {
        "checkpoint": checkpoint,
        "scenario": run.scenario,
        "trials": trials,
        "soft_success": round(run.mean, 4),
        "success_rate": round(run.success_rate, 4),
        "failures_by_maneuver": run.failures_by_maneuver,
        "wall_s": round(result.wall_s, 1),
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m da_engine.policy.select", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("checkpoints", nargs="+", help="checkpoint directories or shipped policy names")
    parser.add_argument("--trials", type=int, default=32, help="episodes per checkpoint")
    parser.add_argument(
        "--scenario",
        nargs="+",
        default=["ID"],
        metavar="ROW",
        help="scenario codes or paper row labels (ID, USDDC, ...), or 'paper' for all 15 rows (default: ID)",
    )
    parser.add_argument(
        "--latent", default=None, help="latent transform config (JSON file or inline JSON) on every frame"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--shards", type=int, default=1, help=SHARDS_HELP)
    args = parser.parse_args(argv)
    scenarios = list(PAPER_SCENARIOS) if args.scenario == ["paper"] else args.scenario
    for scenario in scenarios:  # a typo in the last row should not cost the rows before it
        try:
            as_scenario(scenario)
        except ValueError as error:
            parser.error(f"--scenario {scenario!r}: {error} ('paper' names all 15 rows and stands alone)")
    configure_cpu(args.threads)
    for checkpoint in args.checkpoints:
        by_row: dict[str, float] = {}
        for scenario in scenarios:
            row = select(checkpoint, scenario, args.trials, args.latent, args.shards)
            print(json.dumps(row), flush=True)
            label = paper_label(scenario)
            if label is not None:
                by_row[label] = row["soft_success"]
        if len(by_row) > 1:
            summary = {k: None if v is None else round(v, 4) for k, v in ood_summary(by_row).items()}
            line = {"checkpoint": checkpoint, "rows": list(by_row), "summary": summary}
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
