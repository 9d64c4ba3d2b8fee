"""A policy's memory of where it saw obstacles: silent at first, read in closed loop and training alike."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from da_engine.evaluate import closed_loop, replay
from da_engine.policy.collect import collect_policy_rollouts
from da_engine.policy.data import FeatureSet
from da_engine.policy.memory import ObstacleMemory, remembered_obstacles
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.policy.trainer import TrainConfig, train_policy

SMALL = {"dim": 16, "depth": 1, "heads": 2, "dropout": 0.0}


def _with_memory(plain: DrivingPolicy, steps: int) -> DrivingPolicy:
    policy = DrivingPolicy(replace(plain.config, memory_steps=steps))
    policy.load_state_dict({**policy.state_dict(), **plain.state_dict()})
    return policy.eval()


def _plain(in_dim: int = 8, grid: tuple[int, int] = (2, 3)) -> DrivingPolicy:
    torch.manual_seed(0)
    return DrivingPolicy(PolicyConfig(in_dim=in_dim, grid=grid, obstacle_head=True, **SMALL)).eval()


def test_memory_starts_silent_and_then_steers_the_policy() -> None:
    plain = _plain()
    policy = _with_memory(plain, 3)
    grid, remembered = torch.randn(4, 2, 3, 8), torch.rand(4, 6)
    torch.testing.assert_close(policy(grid, memory=remembered), plain(grid))
    assert policy.memory_proj is not None
    with torch.no_grad():
        policy.memory_proj.weight.normal_()
    assert not torch.allclose(policy(grid, memory=remembered), plain(grid))
    assert not torch.allclose(policy(grid, memory=remembered), policy(grid, memory=torch.zeros(4, 6)))
    # The memory is read, never written by the first pass: the head's flags are the plain policy's.
    torch.testing.assert_close(policy.obstacle_probability(grid), plain.obstacle_probability(grid))
    with pytest.raises(ValueError, match="pass memory"):
        policy(grid)
    with pytest.raises(ValueError, match="pass memory"):
        plain(grid, memory=remembered)


@pytest.mark.parametrize(
    "kwargs",
    [{"memory_steps": -1, "obstacle_head": True}, {"memory_steps": 2}, {"memory_steps": 2, "pool": "mean"}],
)
def test_memory_needs_the_obstacle_head_and_the_cls_token(kwargs: dict) -> None:
    kwargs = {"obstacle_head": True, **kwargs} if "pool" in kwargs else kwargs
    with pytest.raises(ValueError, match="memory_steps"):
        PolicyConfig(in_dim=8, grid=(2, 2), **kwargs)


def test_recorded_samples_remember_their_own_episode_within_the_window() -> None:
    probability = torch.tensor([[0.1], [0.9], [0.2], [0.3], [0.8], [0.4]])
    episodes = np.array([5, 5, 5, 5, 7, 7])
    # 4 control steps back at 2 steps a sample: the two samples before, of the same episode only.
    memory = remembered_obstacles(probability, episodes, memory_steps=4, steps_per_sample=2)
    torch.testing.assert_close(memory[:, 0], torch.tensor([0.0, 0.1, 0.9, 0.9, 0.0, 0.8]))
    memory = remembered_obstacles(probability, episodes, memory_steps=2, steps_per_sample=1)
    torch.testing.assert_close(memory[:, 0], torch.tensor([0.0, 0.1, 0.9, 0.9, 0.0, 0.8]))
    memory = remembered_obstacles(probability, episodes, memory_steps=1, steps_per_sample=1)
    torch.testing.assert_close(memory[:, 0], torch.tensor([0.0, 0.1, 0.9, 0.2, 0.0, 0.8]))
    with pytest.raises(ValueError, match="memory_steps and steps_per_sample"):
        remembered_obstacles(probability, episodes, memory_steps=0, steps_per_sample=1)
    with pytest.raises(ValueError, match="one per sample"):
        remembered_obstacles(probability, episodes[:3], memory_steps=2, steps_per_sample=1)


def test_driving_memory_holds_the_last_steps_of_each_trial() -> None:
    policy = _with_memory(_plain(), 2)
    assert policy.memory_proj is not None
    with torch.no_grad():
        policy.memory_proj.weight.normal_()
    memory = ObstacleMemory(policy, trials=3)
    grids = [torch.randn(3, 2, 3, 8) for _ in range(4)]
    seen = [policy.obstacle_probability(grid) for grid in grids]
    for step, grid in enumerate(grids):
        rows = np.arange(3) if step < 2 else np.array([0, 2])  # trial 1 has ended after two steps
        past = [seen[step - lag][rows] for lag in (1, 2) if step - lag >= 0]
        expected = torch.stack(past).amax(0) if past else torch.zeros(len(rows), 6)
        acted = memory.act(policy, grid[rows], rows)
        torch.testing.assert_close(acted, policy(grid[rows], seen[step][rows], expected))
    with pytest.raises(ValueError, match="memory_steps >= 1"):
        ObstacleMemory(_plain(), trials=3)


def test_closed_loop_drives_a_memory_policy_the_same_in_one_batch_or_shards(fakes) -> None:
    """A silent memory drives as the plain policy does; a trained one drives otherwise, and each
    shard keeps its own trials' memory, so sharding changes nothing."""
    plain = _plain(in_dim=3, grid=(2, 2))
    plain.set_action_stats(torch.tensor([[-0.01, 9.0], [0.01, 11.0]]))  # gentle: trials drive a while
    silent, steering = _with_memory(plain, 5), _with_memory(plain, 5)
    assert steering.memory_proj is not None
    with torch.no_grad():
        steering.memory_proj.weight.normal_(0.0, 30.0)

    def drive(policy: DrivingPolicy, shards: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
        run = {"horizon_s": 6.0, "frame_size": (32, 48), "shards": shards, "record": shards == 1}
        result = closed_loop(policy, fakes.MeanColourFeaturizer(), ["ID"], 4, **run).scenarios[0]
        return result.failure_step, None if result.rollout is None else result.rollout.actions

    base, silent, steered = drive(plain), drive(silent), drive(steering)
    np.testing.assert_array_equal(silent[1], base[1])
    assert steered[1] is not None and base[1] is not None
    assert steered[1].shape != base[1].shape or not np.allclose(steered[1], base[1])
    np.testing.assert_array_equal(drive(steering, shards=2)[0], steered[0])


def _remembered_count_task(n: int, seed: int) -> FeatureSet:
    """Episodes of two samples; a token is an obstacle where feature 2 is its largest. The second
    sample's curvature counts the obstacles of the first: nothing in its own features tells it."""
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(n, 2, 3, 8, generator=gen)
    obstacle = features.argmax(-1) == 2
    curvature = torch.zeros(n)
    curvature[1::2] = 0.05 * obstacle[0::2].flatten(1).sum(1)
    return FeatureSet(
        features.half(),
        torch.stack([curvature, torch.full((n,), 10.0)], 1),
        np.full(n, "lane_stable"),
        np.full(n, "rural-summer-dry-day-car"),
        np.repeat(np.arange(n // 2), 2) + seed * n,
        True,
        {"kind": "synthetic"},
        (16, 24),
        (obstacle * 255).to(torch.uint8),
    )


def test_training_reads_each_samples_memory_of_its_episode() -> None:
    train, val = _remembered_count_task(512, 0), _remembered_count_task(128, 1)
    head_config = TrainConfig(epochs=15, lr=3e-3, obstacle_loss_weight=1.0, obstacle_pos_weight=1.0)
    config = PolicyConfig(in_dim=8, grid=(2, 3), obstacle_head=True, **SMALL)
    torch.manual_seed(0)
    headed = train_policy(config, train, val, head_config).policy  # a head that flags the obstacles
    fit = TrainConfig(epochs=15, lr=3e-3, steps_per_sample=1)
    with_memory = train_policy(_with_memory(headed, 1), train, val, fit)
    without = train_policy(headed, train, val, fit)
    assert with_memory.metrics["val_loss"] < 0.6 * without.metrics["val_loss"]


def test_frame_by_frame_paths_refuse_a_memory_policy_by_name(fakes) -> None:
    policy = _with_memory(_plain(), 3)
    data = _remembered_count_task(4, 0)
    with pytest.raises(ValueError, match="memory_steps.*closed_loop"):
        replay(policy, data)
    with pytest.raises(ValueError, match="memory_steps.*DAgger"):
        collect_policy_rollouts(policy, fakes.MeanColourFeaturizer(), "ID", [0])
