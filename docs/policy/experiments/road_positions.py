"""The city's parking strip read as background: a deploy-time gate variant of the shipped `ours` (session 18).

    python docs/policy/experiments/road_positions.py [--rare 0.1 0.3] [--scenarios USDDC ID ...]
        [--trials 32] [--threads 2] [--shards 2]

In the city the shipped `ours` leaves its lane: the wide asphalt parking strip beside the lane reads
as road (`mini` matches it to "road"), so the road looks wider than any ID road and the policy
centres itself on it (docs/policy/README.md: without the strip the city scores about twice as well). The
background gate replaces roadside patches with a per-position background token but keeps every
"road" patch as a feature. This variant also gates a patch whose best gate word is "road" (by the
gate's margin) at a grid position where ID frames rarely show road: fewer than ``--rare`` of the
frames of 16 expert-driven ID episodes (training seeds, with the collection's start perturbations).
The gate's other rules (margin, the obstacle head's exception, the obstacle channel) stay as shipped.

Measured (session 18, selection seeds; shipped: ID 64 0.988, RWSDC 0.723, USDDC 0.200): ``--rare 0.1``
(49 of 100 positions) ID 0.990, USDDC 0.143, RWSDC 0.651; ``--rare 0.3`` (57) USDDC 0.081. Not shipped:
ID frames show road at the bottom rows' edges too, so the rule cannot reach the strip near the car.

An experiment, not part of the package: it wraps the shipped policy's ``background_mask`` in this
process only, and drives the model-selection seeds.
"""

from __future__ import annotations

import argparse
import json

import torch

from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.featurizers import Featurizer
from da_engine.policy.network import DrivingPolicy, wins_by_margin
from da_engine.policy.seeds import train_seeds
from da_engine.policy.select import drive_on_selection_seeds
from da_engine.runtime import configure_cpu


def road_mask(policy: DrivingPolicy, grid: torch.Tensor) -> torch.Tensor:
    """(B, H'*W') bool: the patch's best gate word is "road", by more than the gate's margin."""
    words = policy.config.gate_vocabulary
    is_road = torch.tensor([word == "road" for word in words])
    return wins_by_margin(grid, policy.gate_basis, is_road, policy.config.gate_margin)


def id_road_share(policy: DrivingPolicy, featurizer: Featurizer, frame_size: tuple[int, int]) -> torch.Tensor:
    """(H'*W',): per grid position, the share of ID expert frames whose patch there reads as road."""
    config = CollectConfig(frame_size=frame_size)
    data = featurize_rollouts(featurizer, collect_expert_rollouts("ID", train_seeds(0, 16), config))
    return road_mask(policy, data.features.float()).float().mean(0)


def gate_rare_road(policy: DrivingPolicy, rare_positions: torch.Tensor) -> None:
    """Wrap ``policy.background_mask``: road patches at ``rare_positions`` (H'*W' bools) are gated too."""
    shipped = policy.background_mask

    def background_mask(grid: torch.Tensor) -> torch.Tensor:
        return shipped(grid) | (road_mask(policy, grid) & rare_positions)

    policy.background_mask = background_mask  # type: ignore[method-assign]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rare", type=float, nargs="+", default=[0.1, 0.3])
    parser.add_argument("--scenarios", nargs="+", default=["USDDC", "ID"])
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--shards", type=int, default=2)
    args = parser.parse_args()
    configure_cpu(args.threads)
    loaded = load_policy("ours")
    featurizer = loaded.featurizer(load_model("mini"))
    share = id_road_share(loaded.policy, featurizer, loaded.frame_size)
    rows, cols = loaded.policy.config.grid
    print(json.dumps({"id_road_share": share.view(rows, cols).round(decimals=2).tolist()}), flush=True)
    for rare in args.rare:
        policy = load_policy("ours").policy
        gate_rare_road(policy, share < rare)
        for scenario in args.scenarios:
            trials = 64 if scenario == "ID" else args.trials
            result = drive_on_selection_seeds(
                policy, featurizer, scenario, trials, loaded.frame_size, shards=args.shards
            )
            (run,) = result.scenarios
            print(
                json.dumps(
                    {
                        "rare": rare,
                        "positions_gated": int((share < rare).sum()),
                        "scenario": scenario,
                        "trials": trials,
                        "soft_success": round(run.mean, 4),
                        "failures_by_maneuver": run.failures_by_maneuver,
                    }
                ),
                flush=True,
            )


if __name__ == "__main__":
    main()
