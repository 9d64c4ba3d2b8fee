"""Two deploy-time variants of the shipped `ours`'s background gate, tried and not shipped (session 12).

    python docs/policy/experiments/gate_variants.py (--obstacle-token P | --certain-margin M)
        [--scenarios RSDDA RFDDA] [--trials 32] [--threads 2]

The shipped gate keeps as a feature every patch the policy's own obstacle head flags (probability >
0.5, an ungated encoder pass first). Out of distribution the head finds what the policy then fails to
react to (it flags 90-94 % of the animal patches, yet most rural collisions with animals are "never
swerved enough"), and in the city it also flags facades (29 % of the building patches, which the gate
then leaves as features). Each variant changes that one rule and is driven on the model-selection seeds:

- ``--obstacle-token P``: a patch the head flags above P reads as the mean ID obstacle token of its
  grid position (the stem's tokens of the patches an obstacle covers >= 25 % of, in 16 expert-driven ID
  episodes of training seeds; `da_engine.policy.trainer.obstacle_targets`), so an unseen animal looks
  like the average car there;
- ``--certain-margin M``: a patch whose best background word wins by more than M is gated even when
  the head flags it (M > the shipped margin 0.02).

An experiment, not part of the package: it replaces the shipped policy's ``forward_features`` in this
process only.
"""

from __future__ import annotations

import argparse
import json

import torch

from da_engine.models import load_model
from da_engine.policy.checkpoint import LoadedPolicy, load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.featurizers import Featurizer
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.seeds import train_seeds
from da_engine.policy.select import drive_on_selection_seeds
from da_engine.policy.trainer import obstacle_targets

OBSTACLE_COVER = 0.25  # share of a token's window an obstacle must cover to count for the mean


def id_obstacle_tokens(loaded: LoadedPolicy, featurizer: Featurizer) -> torch.Tensor:
    """(H'*W', dim): per grid position, the mean stem token of ID obstacle patches there."""
    config = CollectConfig(frame_size=loaded.frame_size, record_obstacles=True)
    data = featurize_rollouts(featurizer, collect_expert_rollouts("ID", train_seeds(0, 16), config))
    covered = obstacle_targets(data, loaded.policy, OBSTACLE_COVER).flatten(1)[..., None].float()
    with torch.no_grad():
        tokens = loaded.policy.stem(data.features.float())
    summed, count = (tokens * covered).sum(0), covered.sum(0)
    overall = summed.sum(0) / count.sum()  # positions no ID obstacle reached
    return torch.where(count > 0, summed / count.clamp(min=1), overall)


def variant_forward(
    policy: DrivingPolicy, obstacle_token: tuple[torch.Tensor, float] | None, certain_margin: float
) -> None:
    """Replace ``policy.forward_features``: ``obstacle_token`` is (per-position tokens, flag probability)."""
    config = policy.config
    assert config.gate_obstacle_threshold is not None

    def forward_features(
        grid: torch.Tensor, obstacle_probability: None = None, memory: None = None
    ) -> torch.Tensor:
        # The variant computes its own flags; the shipped policy has no memory.
        policy.check_input(grid)
        tokens = policy.stem(grid)
        similarity = grid.float() @ policy.gate_basis.T
        background = similarity[..., policy.gate_is_background].max(-1).values
        margin = (background - similarity[..., ~policy.gate_is_background].max(-1).values).flatten(1)
        with torch.no_grad():
            flagged = torch.sigmoid(policy.obstacle_logits(policy._encode(tokens)).flatten(1))
        keep = flagged > config.gate_obstacle_threshold
        gated = (margin > config.gate_margin) & (~keep | (margin > certain_margin))
        tokens = torch.where(gated[..., None], policy.background_token.to(tokens.dtype), tokens)
        if obstacle_token is not None:
            means, flag = obstacle_token
            tokens = torch.where((flagged > flag)[..., None], means.to(tokens.dtype), tokens)
        return policy._encode(tokens)

    policy.forward_features = forward_features  # type: ignore[method-assign]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    variant = parser.add_mutually_exclusive_group(required=True)
    variant.add_argument("--obstacle-token", type=float, metavar="P")
    variant.add_argument("--certain-margin", type=float, metavar="M")
    parser.add_argument("--scenarios", nargs="+", default=["RSDDA", "RFDDA"])
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_policy("ours")
    featurizer = loaded.featurizer(load_model("mini"))
    token = None
    if args.obstacle_token is not None:
        token = (id_obstacle_tokens(loaded, featurizer), args.obstacle_token)
    certain = float("inf") if args.certain_margin is None else args.certain_margin
    variant_forward(loaded.policy, token, certain)
    for scenario in args.scenarios:
        result = drive_on_selection_seeds(loaded.policy, featurizer, scenario, args.trials, loaded.frame_size)
        (run,) = result.scenarios
        print(
            json.dumps(
                {
                    "scenario": scenario,
                    "obstacle_token": args.obstacle_token,
                    "certain_margin": args.certain_margin,
                    "soft_success": round(run.mean, 4),
                    "failures_by_maneuver": run.failures_by_maneuver,
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
