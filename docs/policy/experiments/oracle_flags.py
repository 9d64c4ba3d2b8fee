"""How far would a perfect obstacle head take the shipped `ours`? (session 28)

    python docs/policy/experiments/oracle_flags.py --flags head|oracle|union
        [--scenario USDDC] [--trials 32] [--shards 2] [--threads 2]

The shipped `ours` reads its obstacle head twice: the background gate never gates a patch the head
flags, and the obstacle channel adds the head's probability to every token. In the city the head finds
only half of the obstacle's tokens (recall 0.514; ID 0.979) and flags 17.7 % of the other tokens (ID
2.9 %; session 21, `head_flags.py`). Before training a better head, this asks what one would be worth:
the renderer's label maps give every control step the true obstacle tokens (an obstacle covers at least
2 % of the token's window, the obstacle loss's `TrainConfig.obstacle_threshold`), and the policy, weights
untouched, reads
- ``head``: its own head's probabilities (the shipped policy; the label maps are rendered and ignored),
- ``oracle``: 1 on the true obstacle tokens and 0 elsewhere (recall 1, no false alarm),
- ``union``: the larger of the two (recall 1, the head's false alarms kept).
The episodes are `python -m da_engine.policy.select ours --scenario S`'s (model-selection seeds). Privileged
information, so an upper bound for a better head, not a policy. An experiment, not part of the package.
"""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from da_engine.evaluate import closed_loop, drive_world_factory
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import obstacle_cover
from da_engine.policy.featurizers import Featurizer
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.seeds import SELECTION_SEEDS
from da_engine.policy.trainer import TrainConfig, obstacle_targets
from da_engine.runtime import configure_cpu, tune_allocator


class LabelledWorld:
    """DriveWorld rendering label maps, each frame handed on with its label map as a fourth channel."""

    def __init__(
        self, scenario: Any, num_envs: int, horizon_s: float, control_hz: float, frame_size: tuple[int, int]
    ) -> None:
        self.world = drive_world_factory(
            scenario, num_envs, horizon_s, control_hz, frame_size, render_labels=True
        )
        self.single_action_space = self.world.single_action_space

    def _with_labels(self, obs: Any, info: dict[str, Any]) -> np.ndarray:
        rgb = np.asarray(obs["rgb"] if isinstance(obs, dict) else obs)
        return np.concatenate([rgb, np.asarray(info["labels"])[..., None].astype(rgb.dtype)], axis=-1)

    def reset(self, *, seed: Any = None, options: dict[str, Any] | None = None) -> tuple[Any, Any]:
        obs, info = self.world.reset(seed=seed, options=options)
        return self._with_labels(obs, info), info

    def step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, Any]:
        obs, reward, terminated, truncated, info = self.world.step(actions)
        return self._with_labels(obs, info), reward, terminated, truncated, info


class TrueObstacleFeaturizer:
    """The policy's featurizer on the RGB channels; the true obstacle tokens ride along as one more
    feature channel, which `OracleFlags` takes off again."""

    def __init__(
        self,
        base: Featurizer,
        featurizer_info: dict[str, Any],
        frame_size: tuple[int, int],
        policy: DrivingPolicy,
    ):
        self.base, self.policy = base, policy
        self.info, self.frame_size = featurizer_info, frame_size
        self.text_aligned = base.text_aligned
        self.threshold = TrainConfig().obstacle_threshold

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        features = self.base(np.ascontiguousarray(frames[..., :3]))
        cover = torch.from_numpy(obstacle_cover(frames[..., 3]))
        data = SimpleNamespace(obstacle_cover=cover, featurizer=self.info, frame_size=self.frame_size)
        truth = obstacle_targets(data, self.policy, self.threshold)  # (B, h, w), the grid's positions
        return torch.cat([features, truth[..., None].to(features.dtype)], dim=-1)


class OracleFlags(DrivingPolicy):
    """The shipped policy reading the head's, the true or the union of both obstacle flags."""

    def __init__(self, policy: DrivingPolicy, flags: str) -> None:
        super().__init__(policy.config)
        self.load_state_dict(policy.state_dict())
        self.flags = flags

    def forward_features(
        self,
        grid: torch.Tensor,
        obstacle_probability: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
    ) -> torch.Tensor:
        features, truth = grid[..., :-1], grid[..., -1].flatten(1).float()
        head = torch.sigmoid(self.first_pass_obstacle_logits(features).flatten(1))
        chosen = {"head": head, "oracle": truth, "union": torch.maximum(head, truth)}[self.flags]
        return super().forward_features(features, chosen.to(features.dtype), memory)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flags", choices=("head", "oracle", "union"), required=True)
    parser.add_argument("--scenario", default="USDDC")
    parser.add_argument("--trials", type=int, default=32)
    parser.add_argument("--shards", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    configure_cpu(args.threads)
    tune_allocator()
    loaded = load_policy("ours")
    model = load_model(loaded.manifest["featurizer"]["model_id"])
    policy = OracleFlags(loaded.policy, args.flags).eval()
    featurizer = TrueObstacleFeaturizer(
        loaded.featurizer(model), loaded.manifest["featurizer"], loaded.frame_size, loaded.policy
    )
    result = closed_loop(
        policy,
        featurizer,
        [args.scenario],
        args.trials,
        seed=SELECTION_SEEDS.start,
        frame_size=loaded.frame_size,
        model_selection=True,
        shards=args.shards,
        env_factory=LabelledWorld,
    )
    (run,) = result.scenarios
    summary = {"flags": args.flags, "scenario": run.scenario, "trials": args.trials}
    print(
        json.dumps(
            {
                **summary,
                "soft_success": round(run.mean, 4),
                "failures": run.failures_by_maneuver,
                "reasons": run.failures_by_reason,
                "wall_s": round(result.wall_s, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
