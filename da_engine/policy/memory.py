"""What a policy with ``memory_steps`` remembers: where it saw obstacles in the last control steps.

The memory of a trial is, per token, the largest first-pass obstacle probability
(`DrivingPolicy.obstacle_probability`) over its last ``memory_steps`` control steps, the current one
excluded; a trial that has just started remembers nothing (zeros). `ObstacleMemory` keeps it while
trials are driven in lockstep (`da_engine.evaluate.closed_loop`); `remembered_obstacles` rebuilds the
same quantity for recorded episodes, whose samples are ``steps_per_sample`` control steps apart
(`CollectConfig.frame_stride`), so that training and validation read what driving will.
"""

from __future__ import annotations

from typing import TypeGuard

import numpy as np
import torch

from da_engine.policy.data import FeatureSet
from da_engine.policy.network import DrivingPolicy


class ObstacleMemory:
    """Ring buffer of the last ``policy.config.memory_steps`` first-pass obstacle probabilities of
    ``trials`` trials stepped together."""

    def __init__(self, policy: DrivingPolicy, trials: int) -> None:
        steps = policy.config.memory_steps
        if steps < 1 or policy.memory_proj is None:
            raise ValueError("ObstacleMemory is for policies with memory_steps >= 1 (PolicyConfig)")
        self.buffer = torch.zeros(trials, steps, policy.memory_proj.in_features)
        self.step = 0

    @torch.inference_mode()
    def act(self, policy: DrivingPolicy, grid: torch.Tensor, rows: np.ndarray) -> torch.Tensor:
        """Physical actions of the trials ``rows`` (their features ``grid``), then remember this step.

        Trials not in ``rows`` (ended ones) keep their memory but are not read again.
        """
        probability = policy.obstacle_probability(grid)
        index = torch.as_tensor(rows)
        actions = policy(grid, probability, self.buffer[index].amax(1))
        self.buffer[index, self.step % self.buffer.shape[1]] = probability.float()
        self.step += 1
        return actions


def _remembers(policy: torch.nn.Module) -> TypeGuard[DrivingPolicy]:
    return isinstance(policy, DrivingPolicy) and policy.config.memory_steps > 0


def memory_for(policy: torch.nn.Module, trials: int) -> ObstacleMemory | None:
    """A fresh memory for ``trials`` trials when ``policy`` is a `DrivingPolicy` with one, else None."""
    return ObstacleMemory(policy, trials) if _remembers(policy) else None


def refuse_memory(policy: torch.nn.Module, why: str) -> None:
    """Raise for a policy with a memory where only memoryless driving is supported (``why`` says why)."""
    if _remembers(policy):
        raise ValueError(
            f"this policy remembers its last {policy.config.memory_steps} control steps (memory_steps): {why}"
        )


def remembered_obstacles(
    probability: torch.Tensor, episodes: np.ndarray, memory_steps: int, steps_per_sample: int
) -> torch.Tensor:
    """(N, T) memory of recorded samples from their (N, T) first-pass obstacle probabilities.

    Samples of one episode are consecutive and in time order (`da_engine.policy.collect` records them
    so); an episode is a run of equal ``episodes`` entries. Sample i remembers the samples of its run
    at most ``memory_steps`` control steps before it.
    """
    if memory_steps < 1 or steps_per_sample < 1:
        raise ValueError(
            f"memory_steps and steps_per_sample must be >= 1, got {memory_steps} and {steps_per_sample}"
        )
    if len(probability) != len(episodes):
        raise ValueError(f"probability has {len(probability)} rows, episodes {len(episodes)}: one per sample")
    run = torch.from_numpy(np.cumsum(np.r_[True, episodes[1:] != episodes[:-1]]))
    memory = torch.zeros_like(probability)
    for lag in range(1, min(memory_steps // steps_per_sample, len(probability) - 1) + 1):
        same = (run[lag:] == run[:-lag])[:, None]
        memory[lag:] = torch.where(same, torch.maximum(memory[lag:], probability[:-lag]), memory[lag:])
    return memory


@torch.no_grad()
def dataset_memory(
    policy: DrivingPolicy, data: FeatureSet, steps_per_sample: int, batch_size: int = 256
) -> torch.Tensor | None:
    """(N, T) memory of every sample of ``data`` from ``policy``'s first pass (eval mode); None when the
    policy has no memory."""
    if not policy.config.memory_steps:
        return None
    was_training = policy.training
    policy.eval()
    probability = torch.cat(
        [
            policy.obstacle_probability(data.features[i : i + batch_size])
            for i in range(0, len(data), batch_size)
        ]
    )
    policy.train(was_training)
    return remembered_obstacles(probability, data.episodes, policy.config.memory_steps, steps_per_sample)
