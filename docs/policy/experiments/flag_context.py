"""Three deploy-time variants of the shipped `ours` aimed at the city's unfound obstacle (session 22).

    python docs/policy/experiments/flag_context.py --variant corrected-flags|calm-flags|prompt-drift
        [--scenario USDDC] [--trials 32] [--shards 2] [--threads 2]

The shipped `ours` (drift removal in front of its stem, session 21) finds only half of the tokens of the
city's obstacle with its obstacle head (recall 0.514, ID 0.979), and what the head does not flag the
background gate may read as roadside. Each variant changes one thing, weights untouched, and drives the
model-selection seeds (`python -m da_engine.policy.select ours --scenario S` is the baseline):

- ``corrected-flags``: the head's first pass reads the drift-removed features, as the driving pass does,
  instead of the raw ones.
- ``calm-flags``: a second first pass in which the patches the gate would send to the background token
  already are that token, so the head sees the obstacle against ID-like surroundings; a patch counts
  as flagged when either pass flags it.
- ``prompt-drift``: the drift directions taken from `mini`'s attribute prompts ("a road, in winter",
  "a driving scene, at night", ...: what its captions said of conditions in training) instead of the
  six default words, one direction per default pair (same span size).

An experiment, not part of the package.
"""

from __future__ import annotations

import argparse
import json

import torch
from torch.nn.functional import normalize

from da_engine.models import VisionLanguageModel, load_model
from da_engine.models.mini.vocab import attribute_prompts
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.select import drive_on_selection_seeds
from da_engine.runtime import configure_cpu, tune_allocator

# The attribute behind each of `da_engine.policy.drift.DEFAULT_PAIRS`, in that order.
PROMPT_PAIRS = (
    ("season", "summer", "winter"),
    ("season", "summer", "fall"),
    ("season", "summer", "spring"),
    ("time", "day", "night"),
    ("weather", "dry", "rain"),
    ("scene", "rural", "urban"),
)


class FlagVariant(DrivingPolicy):
    """The shipped policy whose first-pass obstacle flags come from ``variant``'s rule."""

    def __init__(self, policy: DrivingPolicy, variant: str) -> None:
        super().__init__(policy.config)
        self.load_state_dict(policy.state_dict())
        self.variant = variant  # an instance attribute, so that it pickles into the shard processes

    def flags(self, grid: torch.Tensor) -> torch.Tensor:
        """(B, H', W', D) -> (B, h*w) obstacle probability the gate's exception reads."""
        if self.variant == "corrected-flags":
            tokens = self.stem(self.remove_drift(grid))
            return torch.sigmoid(self.obstacle_logits(self._encode(tokens)).flatten(1))
        raw = self.stem(grid)
        calm = torch.where(self.background_mask(grid)[..., None], self.background_token.to(raw.dtype), raw)
        logits = [self.obstacle_logits(self._encode(tokens)).flatten(1) for tokens in (raw, calm)]
        return torch.sigmoid(torch.maximum(*logits))

    def forward_features(
        self,
        grid: torch.Tensor,
        obstacle_probability: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if obstacle_probability is None:
            with torch.no_grad():
                obstacle_probability = self.flags(grid)
        return super().forward_features(grid, obstacle_probability, memory)


def prompt_directions(model: VisionLanguageModel) -> torch.Tensor:
    """(6, D) orthonormal basis of the attribute-prompt differences, one per default drift pair."""

    def mean_prompt(name: str, value: str) -> torch.Tensor:
        with torch.no_grad():
            embeddings = model.encode_text(attribute_prompts(name, value), templates=["{}"])
        return normalize(embeddings.float().mean(0), dim=0)

    differences = [mean_prompt(name, out) - mean_prompt(name, in_) for name, in_, out in PROMPT_PAIRS]
    basis, _ = torch.linalg.qr(torch.stack(differences).T.double())
    return basis.T.float()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", choices=("corrected-flags", "calm-flags", "prompt-drift"), required=True)
    parser.add_argument("--scenario", default="USDDC")
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--shards", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    configure_cpu(args.threads)
    tune_allocator()
    loaded = load_policy("ours")
    model = load_model(loaded.manifest["featurizer"]["model_id"])
    policy = loaded.policy
    if args.variant == "prompt-drift":
        policy.set_drift(prompt_directions(model), policy.drift_id_mean.clone())
    else:
        policy = FlagVariant(policy, args.variant).eval()
    result = drive_on_selection_seeds(
        policy, loaded.featurizer(model), args.scenario, args.trials, loaded.frame_size, shards=args.shards
    )
    (run,) = result.scenarios
    summary = {"variant": args.variant, "scenario": run.scenario, "trials": args.trials}
    print(json.dumps({**summary, "soft_success": round(run.mean, 4), "failures": run.failures_by_maneuver}))


if __name__ == "__main__":
    main()
