"""The background gate tried on the shipped `ours` before training one (session 11).

    python docs/policy/experiments/gate_at_deploy.py [--policy DIR] [--background WORD ...] [--margin 0]
        [--scenarios ID RWSDC USDDC] [--trials 32]

A latent transform between featurizer and policy: every patch whose best-matching DriveWorld class
word is a background word (by at least ``--margin`` over the best other word) gets the mean feature
that background patches have at its grid position in expert-driven ID frames (32 episodes of seeds
7,000,000+, every 5th of the first 60 steps). The shipped policy is driven on the model-selection
seeds. If the roadside is what steers it wrong out of distribution, showing it an average ID roadside
everywhere should help there and cost little in ID. `da_engine.policy.train --gate-background` is the
trained form (one learned background token instead of the position means). It ran on session 10's
`ours`, which has no gate; the shipped `ours` has one since session 11, so to reproduce pass session
10's checkpoint (`git show cc63f3e:da_engine/assets/policies/ours/...` into a directory) as ``--policy``.
"""

from __future__ import annotations

import argparse
import json

import torch

from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.featurizers import Featurizer
from da_engine.policy.gate import ROADSIDE_WORDS
from da_engine.policy.select import drive_on_selection_seeds
from da_engine.world.env import DriveWorld
from da_engine.world.labels import CLASS_WORDS


class DeployedGate:
    def __init__(
        self, basis: torch.Tensor, background: torch.Tensor, margin: float, means: torch.Tensor
    ) -> None:
        self.basis, self.background, self.margin, self.means = basis, background, margin, means

    def mask(self, features: torch.Tensor) -> torch.Tensor:
        similarity = features.float() @ self.basis.T
        best_background = similarity[..., self.background].max(-1).values
        return best_background - similarity[..., ~self.background].max(-1).values > self.margin

    def __call__(self, features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        means = self.means.to(features.dtype).expand_as(features)
        return torch.where(self.mask(features)[..., None], means, features)


def id_background_means(featurizer: Featurizer, gate: DeployedGate) -> torch.Tensor:
    env = DriveWorld(["ID"], num_envs=32)
    frames, _ = env.reset(seed=list(range(7_000_000, 7_000_032)))
    sums, counts = 0.0, 0.0
    for step in range(60):
        if step % 5 == 0:
            features = featurizer(frames)
            mask = gate.mask(features)
            sums = sums + (features * mask[..., None]).sum(0)
            counts = counts + mask.sum(0)
        frames, *_ = env.step(env.expert_action())
    return sums / torch.as_tensor(counts).clamp(min=1)[..., None]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", default="ours", help="checkpoint directory or shipped policy name")
    parser.add_argument("--background", nargs="+", default=list(ROADSIDE_WORDS))
    parser.add_argument("--margin", type=float, default=0.0)
    parser.add_argument("--scenarios", nargs="+", default=["ID", "RWSDC", "USDDC"])
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loaded, model = load_policy(args.policy), load_model("mini")
    featurizer = loaded.featurizer(model)
    basis = torch.nn.functional.normalize(model.encode_text(list(CLASS_WORDS)).float(), dim=-1)
    background = torch.tensor([word in args.background for word in CLASS_WORDS])
    gate = DeployedGate(basis, background, args.margin, torch.zeros(()))
    gate.means = id_background_means(featurizer, gate)
    for scenario in args.scenarios:
        result = drive_on_selection_seeds(
            loaded.policy, featurizer, scenario, args.trials, loaded.frame_size, latent_transform=gate
        )
        (run,) = result.scenarios
        print(
            json.dumps(
                {
                    "scenario": scenario,
                    "margin": args.margin,
                    "soft_success": round(run.mean, 4),
                    "failures_by_maneuver": run.failures_by_maneuver,
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
