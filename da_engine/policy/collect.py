"""Guided policy learning data: the privileged expert's labels on states a driver visits.

Two drivers, one recorder. The recorded label is always the expert's clean action at the visited
state; what differs is who drives:

* `collect_expert_rollouts`: the expert plus temporally correlated noise (AR(1), DART-style), so the
  car actually drifts and the labels include recoveries; optionally, at a fraction of obstacles, a late
  reaction (the driver keeps following its lane for a moment after the expert has begun to swerve),
  so the labels include the hard swerve a policy needs when it notices an obstacle late. Without it
  expert data never shows the ego still in its lane with an obstacle close ahead, and a policy that
  misses the first, distant frames of an obstacle has never seen what to do next;
* `collect_policy_rollouts`: the learned policy, handing each step to the expert with probability
  ``expert_prob`` (DAgger), so the labels cover the states the policy itself gets into.

Episodes start perturbed (uniform +-1 m lateral, +-0.04 rad heading: the lineage's values) and run in
lockstep batches of a DriveWorld; a frame is recorded every ``frame_stride`` control steps until the
episode ends (horizon or a failure). Reset seeds come from `da_engine.policy.seeds` (training and
validation ranges), so evaluation seeds never replay a training episode. With ``record_obstacles`` the
world also renders label maps, and each frame keeps where obstacles are (`obstacle_cover`), the target of
the policy's auxiliary obstacle loss.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from da_engine.policy.data import OBSTACLE_CELL_PX, RolloutSet
from da_engine.policy.featurizers import Featurizer
from da_engine.policy.memory import refuse_memory
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.seeds import train_seeds, validation_seeds
from da_engine.world.expert import ExpertConfig
from da_engine.world.labels import CLASS_ID
from da_engine.world.scenario import ACTORS


@dataclass(frozen=True)
class CollectConfig:
    start_lateral_m: float = 1.0
    start_heading_rad: float = 0.04
    noise_curvature: float = 0.005  # stationary std of the executed-curvature noise (1/m)
    noise_speed: float = 0.3  # stationary std of the executed-speed noise (m/s)
    noise_correlation: float = 0.9  # AR(1) coefficient per control step (about 1 s memory at 10 Hz)
    # Chance the driver reacts late to an avoidance maneuver, and the uniform range of that delay. Use
    # with an expert catch_up_freq > 1: a soft expert cannot recover from a late start, so its labels
    # there would teach nothing. Off by default (the shipped policies were trained without).
    late_reaction_prob: float = 0.0
    late_reaction_s: tuple[float, float] = (0.3, 1.2)
    expert: ExpertConfig = ExpertConfig()  # the labelling expert of the recording world
    record_obstacles: bool = False  # keep each frame's obstacle_cover (renders label maps too)
    frame_stride: int = 2  # record every n-th control step (neighbouring frames are near duplicates)
    batch_envs: int = 16  # episodes stepped in lockstep
    horizon_s: float = 20.0
    control_hz: float = 10.0
    frame_size: tuple[int, int] = (96, 160)

    def __post_init__(self) -> None:
        if self.noise_curvature < 0 or self.noise_speed < 0 or not 0 <= self.noise_correlation < 1:
            raise ValueError("noise_curvature and noise_speed must be >= 0, noise_correlation in [0, 1)")
        low, high = self.late_reaction_s
        if not 0 <= self.late_reaction_prob <= 1 or not 0 <= low <= high:
            raise ValueError(
                "late_reaction_prob must be in [0, 1] and late_reaction_s a (low, high) range with "
                f"0 <= low <= high, got {self.late_reaction_prob}, {self.late_reaction_s}"
            )
        if self.frame_stride < 1 or self.batch_envs < 1:
            raise ValueError(
                f"frame_stride and batch_envs must be >= 1, got {self.frame_stride}, {self.batch_envs}"
            )


@dataclass(frozen=True)
class DataConfig:
    """Which in-distribution episodes to record (seed ranges in `da_engine.policy.seeds`)."""

    scenario: str | None = None  # default: the world's ID scenario
    train_episodes: int = 48
    val_episodes: int = 12
    horizon_s: float = 20.0
    data_seed: int = 0
    frame_size: tuple[int, int] = (96, 160)
    late_reaction_prob: float = 0.0  # see CollectConfig
    expert: ExpertConfig = ExpertConfig()
    record_obstacles: bool = False
    start_lateral_m: float = CollectConfig.start_lateral_m

    def collect_config(self) -> CollectConfig:
        return CollectConfig(
            start_lateral_m=self.start_lateral_m,
            horizon_s=self.horizon_s,
            frame_size=self.frame_size,
            late_reaction_prob=self.late_reaction_prob,
            expert=self.expert,
            record_obstacles=self.record_obstacles,
        )


WorldFactory = Callable[[Any, int, CollectConfig], Any]


def drive_world(scenario: Any, num_envs: int, config: CollectConfig) -> Any:
    from da_engine.world.env import DriveWorld

    height, width = config.frame_size
    return DriveWorld(
        [scenario],
        num_envs=num_envs,
        height=height,
        width=width,
        horizon_s=config.horizon_s,
        control_hz=config.control_hz,
        start_lateral_m=config.start_lateral_m,
        start_heading_rad=config.start_heading_rad,
        autoreset="disabled",
        render_labels=config.record_obstacles,
        expert=config.expert,
    )


def obstacle_cover(labels: np.ndarray) -> np.ndarray:
    """(n, H, W) label maps -> (n, H/8, W/8) uint8: 255 x the share of each 8x8 cell that is an obstacle."""
    n, height, width = labels.shape
    cell = OBSTACLE_CELL_PX
    rows, cols = height // cell, width // cell
    hit = np.isin(labels[:, : rows * cell, : cols * cell], [CLASS_ID[actor] for actor in ACTORS])
    share = hit.reshape(n, rows, cell, cols, cell).mean(axis=(2, 4))
    return np.round(share * 255).astype(np.uint8)


@dataclass
class StepContext:
    """What a driver may look at in one control step (arrays over the batch's envs)."""

    frames: np.ndarray  # (n, H, W, 3) observations
    expert: np.ndarray  # (n, 2) the expert's action (the recorded label)
    maneuver: np.ndarray  # (n,) str: the expert's maneuver at this state
    active: np.ndarray  # (n,) bool: episode still running
    env: Any  # the recording world, for `lane_keeping`

    def lane_keeping(self) -> np.ndarray:
        """(n, 2) the expert's action if it ignored the obstacles (computed on demand: rarely needed)."""
        return self.env.expert_action(ignore_obstacles=np.ones(len(self.expert), dtype=bool))


Driver = Callable[[StepContext], np.ndarray]  # -> (n, 2) action to execute


def collect_batch(
    env: Any,
    seeds: Sequence[int],
    config: CollectConfig,
    driver: Driver,
    env_index: Sequence[int] | None = None,
    label_executed: bool = False,
) -> list[RolloutSet]:
    """One lockstep batch; a RolloutSet per episode, cut at its end. ``env_index``: replay the episodes
    of those batch positions (DriveWorld's reset option); ``label_executed``: record the executed action
    as the label instead of the expert's."""
    n = len(seeds)
    low, high = env.single_action_space.low, env.single_action_space.high
    options = None if env_index is None else {"env_index": list(env_index)}
    obs, info = env.reset(seed=list(seeds), options=options)
    frames, labels, maneuvers, alive, covers = [], [], [], [], []
    active = np.ones(n, dtype=bool)
    for step in range(round(config.horizon_s * config.control_hz)):
        expert = env.expert_action()
        maneuver = np.asarray(info["maneuver"], dtype=str)  # of the state the frame shows
        action = np.clip(driver(StepContext(np.asarray(obs), expert, maneuver, active, env)), low, high)
        if step % config.frame_stride == 0:
            frames.append(np.asarray(obs))
            labels.append(action.astype(np.float32) if label_executed else expert)
            maneuvers.append(maneuver)
            alive.append(active.copy())
            if config.record_obstacles:
                covers.append(obstacle_cover(np.asarray(info["labels"])))
        obs, _, terminated, truncated, info = env.step(action)
        active &= ~(np.asarray(terminated) | np.asarray(truncated))
        if not active.any():
            break
    frames_, labels_, maneuvers_, alive_ = (np.stack(x, axis=1) for x in (frames, labels, maneuvers, alive))
    covers_ = np.stack(covers, axis=1) if covers else None
    code = env.scenarios[0].code
    return [
        RolloutSet(
            frames_[i][keep],
            labels_[i][keep],
            maneuvers_[i][keep],
            np.full(int(keep.sum()), code),
            np.full(int(keep.sum()), seeds[i]),
            None if covers_ is None else covers_[i][keep],
        )
        for i, keep in enumerate(alive_)
    ]


def _noisy_expert(config: CollectConfig, n: int, rng: np.random.Generator) -> Driver:
    scale = np.array([config.noise_curvature, config.noise_speed])
    innovation = scale * np.sqrt(1 - config.noise_correlation**2)
    noise = rng.normal(size=(n, 2)) * scale
    avoiding = np.zeros(n, dtype=bool)
    late_steps = np.zeros(n, dtype=np.int64)  # control steps left to keep ignoring the obstacle

    def drive(step: StepContext) -> np.ndarray:
        nonlocal noise, avoiding
        if config.late_reaction_prob > 0:  # no draws otherwise: the noise stream stays as it was
            starts = (step.maneuver == "avoidance") & ~avoiding
            late = starts & (rng.random(n) < config.late_reaction_prob)
            delay = rng.uniform(*config.late_reaction_s, size=n) * config.control_hz
            late_steps[late] = np.round(delay[late])
            avoiding = step.maneuver == "avoidance"
        ignoring = late_steps > 0
        action = step.expert + noise
        if ignoring.any():
            late_steps[ignoring] -= 1
            action[ignoring] = step.lane_keeping()[ignoring] + noise[ignoring]
        noise = config.noise_correlation * noise + rng.normal(size=(n, 2)) * innovation
        return action

    return drive


def _collect(
    scenario: Any,
    seeds: Sequence[int],
    config: CollectConfig,
    world_factory: WorldFactory,
    make_driver: Callable[[int, np.random.Generator], Driver],
) -> RolloutSet:
    if not len(seeds):
        raise ValueError("seeds must hold at least one episode seed")
    seeds = [int(s) for s in seeds]
    parts: list[RolloutSet] = []
    for start in range(0, len(seeds), config.batch_envs):
        chunk = seeds[start : start + config.batch_envs]
        driver = make_driver(len(chunk), np.random.default_rng([chunk[0], len(chunk), 7]))
        parts += collect_batch(world_factory(scenario, len(chunk), config), chunk, config, driver)
    return RolloutSet.concatenate(parts)


def collect_expert_rollouts(
    scenario: Any,
    seeds: Sequence[int],
    config: CollectConfig = CollectConfig(),
    world_factory: WorldFactory = drive_world,
) -> RolloutSet:
    """Perturbed, noise-injected expert episodes (one per reset seed) with the expert's clean labels."""
    return _collect(scenario, seeds, config, world_factory, lambda n, rng: _noisy_expert(config, n, rng))


def collect_policy_rollouts(
    policy: DrivingPolicy,
    featurizer: Featurizer,
    scenario: Any,
    seeds: Sequence[int],
    config: CollectConfig = CollectConfig(),
    expert_prob: float = 0.25,
    world_factory: WorldFactory = drive_world,
) -> RolloutSet:
    """DAgger episodes: the policy drives (the expert takes a step with ``expert_prob``), expert labels."""
    if not 0 <= expert_prob <= 1:
        raise ValueError(f"expert_prob must be in [0, 1], got {expert_prob}")
    refuse_memory(policy, "DAgger rollouts keep no memory (train it without DAgger rounds)")
    policy.eval()

    def make_driver(n: int, rng: np.random.Generator) -> Driver:
        @torch.inference_mode()
        def drive(step: StepContext) -> np.ndarray:
            action = step.expert.copy()
            rows = np.flatnonzero(step.active & (rng.random(n) >= expert_prob))
            if rows.size:
                action[rows] = policy(featurizer(step.frames[rows])).float().numpy()
            return action

        return drive

    return _collect(scenario, seeds, config, world_factory, make_driver)


def collect_dataset(
    data: DataConfig, directory: str | Path, config: CollectConfig | None = None
) -> tuple[RolloutSet, RolloutSet, dict[str, Any]]:
    """Training and validation rollouts of ``data`` (recorded once, then loaded from ``directory``)."""
    from da_engine.world.scenario import ID_SCENARIO, as_scenario

    scenario = as_scenario(data.scenario) if data.scenario is not None else ID_SCENARIO
    config = config or data.collect_config()
    splits = {
        "train": train_seeds(data.data_seed, data.train_episodes),
        "val": validation_seeds(data.data_seed, data.val_episodes),
    }
    # The expert's settings (inside the collect config) are part of the key: its actions are the labels.
    info: dict[str, Any] = {"scenario": scenario.code, "collect": asdict(config)}
    key = hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()[:12]
    sets = []
    for name, seeds in splits.items():
        path = Path(directory) / f"{name}-{scenario.code}-seeds{seeds.start}-{len(seeds)}-{key}.npz"
        if path.exists():
            rollouts = RolloutSet.load(path)
        else:
            rollouts = collect_expert_rollouts(scenario, seeds, config)
            path.parent.mkdir(parents=True, exist_ok=True)
            rollouts.save(path)
        sets.append(rollouts)
        info[f"{name}_seeds"] = [seeds.start, seeds.stop]
        info[f"{name}_frames"] = len(rollouts)
    return sets[0], sets[1], info
