"""How often each policy's obstacle head flags obstacle and other tokens, per scenario (session 15).

    python docs/policy/experiments/head_flags.py CKPT [CKPT ...] [--scenarios ID RWSDC RSDDA]
        [--episodes 4] [--threads 2]

Expert-driven episodes of training seeds, recorded with label maps; a token is an obstacle token when
an obstacle covers >= 2 % of its cell (the obstacle loss's targets) and flagged when the head's
first-pass probability exceeds 0.5 (what the gate's exception reads). Prints recall on the obstacle
tokens and the share of the other tokens flagged. All checkpoints must share one featurizer.
Since session 21 also how the policy acts on those frames (open loop): ``swerve``, its curvature along
the expert's over the expert's, on the avoidance frames where the expert steers harder than 0.04 1/m
(1: swerves as the expert does, 0: not at all), and ``lane``, its mean curvature error on lane-stable
frames (1/m).
"""

from __future__ import annotations

import argparse

import torch

from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.seeds import train_seeds
from da_engine.policy.trainer import obstacle_targets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", help="checkpoint directories or shipped policy names")
    parser.add_argument("--scenarios", nargs="+", default=["ID", "RWSDC", "RSDDA"])
    parser.add_argument("--episodes", type=int, default=4, help="expert episodes per scenario")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policies = {name: load_policy(name) for name in args.checkpoints}
    first = next(iter(policies.values()))
    featurizer = first.featurizer(load_model(first.manifest["model_id"]))
    config = CollectConfig(frame_size=first.frame_size, record_obstacles=True)
    for scenario in args.scenarios:
        data = featurize_rollouts(
            featurizer, collect_expert_rollouts(scenario, train_seeds(0, args.episodes), config)
        )
        for name, loaded in policies.items():
            truth = obstacle_targets(data, loaded.policy, 0.02).flatten(1)
            batches = [data.features[i : i + 256].float() for i in range(0, len(data), 256)]
            with torch.no_grad():
                logits = [loaded.policy.first_pass_obstacle_logits(batch).flatten(1) for batch in batches]
                curvature = torch.cat([loaded.policy(batch)[:, 0] for batch in batches])
            flagged = torch.cat(logits) > 0  # probability > 0.5
            recall, other = flagged[truth].float().mean(), flagged[~truth].float().mean()
            expert = data.actions[:, 0]
            hard = torch.from_numpy(data.maneuvers == "avoidance") & (expert.abs() > 0.04)
            swerve = (curvature[hard] * expert[hard].sign()).mean() / expert[hard].abs().mean()
            stable = torch.from_numpy(data.maneuvers == "lane_stable")
            lane = (curvature[stable] - expert[stable]).abs().mean()
            print(
                f"{scenario} {name}: recall {float(recall):.3f}, other tokens flagged {float(other):.4f}, "
                f"swerve {float(swerve):.3f} ({int(hard.sum())} frames), lane {float(lane):.4f}"
            )


if __name__ == "__main__":
    main()
