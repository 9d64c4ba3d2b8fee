"""Closed-loop and replay evaluation of a driving policy, with an optional latent transform.

Closed loop (the paper's protocol): per scenario, ``trials`` episodes of ``horizon_s`` seconds run in
lockstep as one batch of a vector env, so rendering, featurizing, the latent transform and the policy
each run once per control step for all trials. A trial's **soft success** is the fraction of the
horizon driven before its first failure: with T = round(horizon_s * control_hz) control steps, a trial
whose first failure is reported by step k (1-based) drove k - 1 clean steps and scores (k - 1) / T
(DriveWorld's own ``info["progress"]`` and episode return count the same way, so a failure on the
first step scores 0 and only a clean run scores 1); a trial that reaches the horizon, or ends without
a failure (truncated), scores 1. Each failure is attributed to the maneuver the world labels at that
step (lane_stable / avoidance / recovery) and to its reason (collision, off_lane, heading, ...).
Policy actions are saturated to the env's action space (the vehicle's curvature and speed limits), as
actuators would be.

Replay: the policy on recorded frames (a `FeatureSet` of cached features, or a `RolloutSet` plus a
featurizer): agreement with the expert per maneuver and, with a latent transform, how much the
transform changes the policy's actions relative to the untransformed policy on the same frames.

Trial seeds are ``seed .. seed + trials - 1`` for every scenario, outside the training and validation
ranges (`da_engine.policy.seeds`); with ``model_selection=True`` they must instead lie in the
model-selection range, so choosing between policies never looks at an evaluation seed.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from da_engine.policy.data import FeatureSet, RolloutSet, featurize_rollouts
from da_engine.policy.featurizers import Featurizer, LatentTransform, apply_latent
from da_engine.policy.network import ACTION_NAMES, DrivingPolicy
from da_engine.policy.seeds import check_evaluation_seeds, check_selection_seeds

MANEUVERS = ("lane_stable", "avoidance", "recovery")
SHARDS_HELP = (
    "run each scenario's trials as this many lockstep blocks, one thread each with an equal share of "
    "the torch threads (much faster on a shared CPU; a random latent transform's draws depend on it; "
    "default 1)"
)


class EvaluationCancelled(RuntimeError):
    """Raised when ``should_stop()`` returned True between two control steps."""


class VectorEnv(Protocol):
    """The slice of the DriveWorld (gymnasium vector env) contract evaluation relies on.

    ``reset`` takes one seed per env. Sharded evaluation (``closed_loop(shards > 1)``) also passes
    ``options={"env_index": [...]}``: the positions the shard's envs hold in the whole batch, which an
    env that mixes an env's index into its seeding (DriveWorld does) must use instead of 0..n-1.
    """

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, Any]: ...

    def step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, Any]: ...


EnvFactory = Callable[[Any, int, float, float, tuple[int, int]], VectorEnv]


def drive_world_factory(
    scenario: Any, num_envs: int, horizon_s: float, control_hz: float, frame_size: tuple[int, int]
) -> VectorEnv:
    """Default env: a DriveWorld of ``num_envs`` copies of one scenario (object, code or paper row label)."""
    from da_engine.world.env import DriveWorld

    height, width = frame_size
    # autoreset "disabled": an ended trial stays frozen instead of starting a new episode.
    return DriveWorld(
        [scenario],
        num_envs=num_envs,
        height=height,
        width=width,
        horizon_s=horizon_s,
        control_hz=control_hz,
        autoreset="disabled",
    )


def _scenario_code(scenario: Any) -> str:
    return str(getattr(scenario, "code", scenario))


@dataclass(frozen=True)
class EvalProgress:
    scenario: str
    scenario_index: int
    num_scenarios: int
    step: int
    steps: int

    @property
    def fraction(self) -> float:
        return (self.scenario_index + self.step / self.steps) / self.num_scenarios


@dataclass
class Rollout:
    """Per-step record of one scenario's trials (T' <= T steps actually run)."""

    actions: np.ndarray  # (T', trials, 2) commanded (curvature, speed)
    ego: dict[str, np.ndarray]  # field -> (T', trials): the world's ``info["ego"]`` after each step
    maneuvers: np.ndarray  # (T', trials) str
    alive: np.ndarray  # (T', trials) bool: the trial had not failed/ended before this step
    frames: np.ndarray | None  # (T', record_frames, H, W, 3) uint8 frames the policy saw, first trials
    # (T', trials, 2) what the privileged expert would have commanded in each state the policy reached
    # (envs with ``expert_action()``, like DriveWorld; None otherwise): the closed-loop error to debug.
    expert_actions: np.ndarray | None = None


def _count(labels: np.ndarray, known: Sequence[str]) -> dict[str, int]:
    counts = Counter(str(x) for x in labels if x)
    return {**dict.fromkeys(known, 0), **counts}


@dataclass
class ScenarioResult:
    scenario: str
    seeds: np.ndarray  # (trials,) reset seed of each trial
    soft_success: np.ndarray  # (trials,) in [0, 1]
    failure_step: np.ndarray  # (trials,) 1-based control step of the first failure, 0 if none
    failure_reason: np.ndarray  # (trials,) str, "" if none
    failure_maneuver: np.ndarray  # (trials,) str, "" if none
    horizon_steps: int
    rollout: Rollout | None = None

    @property
    def mean(self) -> float:
        return float(self.soft_success.mean())

    @property
    def success_rate(self) -> float:
        """Hard success: trials with no failure at all."""
        return float((self.failure_step == 0).mean())

    @property
    def failures_by_maneuver(self) -> dict[str, int]:
        return _count(self.failure_maneuver, MANEUVERS)

    @property
    def failures_by_reason(self) -> dict[str, int]:
        return _count(self.failure_reason, ())

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "soft_success": self.mean,
            "success_rate": self.success_rate,
            "trials": len(self.soft_success),
            "failures_by_maneuver": self.failures_by_maneuver,
            "failures_by_reason": self.failures_by_reason,
            "per_trial": {
                "seed": self.seeds.tolist(),
                "soft_success": self.soft_success.tolist(),
                "failure_step": self.failure_step.tolist(),
                "failure_reason": self.failure_reason.tolist(),
                "failure_maneuver": self.failure_maneuver.tolist(),
            },
        }


@dataclass
class ClosedLoopResult:
    scenarios: list[ScenarioResult]
    trials: int
    horizon_s: float
    control_hz: float
    seed: int
    wall_s: float
    transform: dict[str, Any] | None = None  # latent transform's to_config(), when it has one

    @property
    def mean(self) -> float:
        """Soft success over every trial of every scenario (scenarios weigh equally: same trial count)."""
        return float(np.mean([r.mean for r in self.scenarios]))

    def by_scenario(self) -> dict[str, float]:
        return {r.scenario: r.mean for r in self.scenarios}

    @property
    def failures_by_maneuver(self) -> dict[str, int]:
        return _count(np.concatenate([r.failure_maneuver for r in self.scenarios]), MANEUVERS)

    @property
    def failures_by_reason(self) -> dict[str, int]:
        return _count(np.concatenate([r.failure_reason for r in self.scenarios]), ())

    def to_dict(self) -> dict[str, Any]:
        return {
            "soft_success": self.mean,
            "by_scenario": self.by_scenario(),
            "failures_by_maneuver": self.failures_by_maneuver,
            "failures_by_reason": self.failures_by_reason,
            "trials": self.trials,
            "horizon_s": self.horizon_s,
            "control_hz": self.control_hz,
            "seed": self.seed,
            "wall_s": self.wall_s,
            "transform": self.transform,
            "scenarios": [r.to_dict() for r in self.scenarios],
        }


def _per_env(info: dict[str, Any], key: str, num_envs: int) -> np.ndarray | None:
    value = info.get(key) if isinstance(info, dict) else None
    if value is None:
        return None
    array = np.asarray(value)
    if array.shape[:1] != (num_envs,):
        raise ValueError(
            f"env info[{key!r}] must have one entry per env ({num_envs}), got shape {array.shape}"
        )
    return array


def _failure_labels(info: dict[str, Any], num_envs: int) -> np.ndarray:
    """info["failure"] per env as str, "" for no failure (None / "" / "none" all mean no failure)."""
    raw = _per_env(info, "failure", num_envs)
    if raw is None:
        return np.full(num_envs, "", dtype=object)
    labels = np.array(
        ["" if x is None or str(x) in ("", "none", "None") else str(x) for x in raw], dtype=object
    )
    return labels


def _maneuver_labels(info: dict[str, Any], num_envs: int) -> np.ndarray:
    raw = _per_env(info, "maneuver", num_envs)
    if raw is None:
        return np.full(num_envs, "", dtype=object)
    if raw.dtype.kind in "iu":  # integer codes index the maneuver names
        return np.array([MANEUVERS[int(x)] for x in raw], dtype=object)
    return raw.astype(str).astype(object)


class _Trials:
    """One lockstep block of a scenario's trials and its own env: all the trials, or one shard of them."""

    def __init__(
        self,
        env: VectorEnv,
        seeds: np.ndarray,
        reset_options: dict[str, Any] | None,
        generator: torch.Generator,
        record: bool,
        record_frames: int,
    ) -> None:
        self.env, self.seeds, self.generator = env, seeds, generator
        self.record, self.record_frames = record, record_frames
        trials = len(seeds)
        self.obs, _ = env.reset(seed=[int(s) for s in seeds], options=reset_options)
        self.active = np.ones(trials, dtype=bool)  # not yet failed or ended
        self.failure_step = np.zeros(trials, dtype=np.int64)
        self.failure_reason = np.full(trials, "", dtype=object)
        self.failure_maneuver = np.full(trials, "", dtype=object)
        self.log: dict[str, list[Any]] = {
            k: [] for k in ("actions", "ego", "maneuvers", "alive", "frames", "expert")
        }
        self.expert = getattr(env, "expert_action", None) if record else None
        space = getattr(env, "single_action_space", None)
        self.low, self.high = (space.low, space.high) if space is not None else (-np.inf, np.inf)

    @torch.inference_mode()
    def advance(
        self,
        step: int,
        policy: DrivingPolicy,
        featurizer: Featurizer,
        latent_transform: LatentTransform | None,
    ) -> None:
        """Control step ``step`` (1-based): featurize the live trials, act, step the env, book failures."""
        trials = len(self.seeds)
        frames = np.asarray(self.obs["rgb"] if isinstance(self.obs, dict) else self.obs)
        actions = np.zeros((trials, len(ACTION_NAMES)), dtype=np.float32)
        # Only trials still driving are featurized: the others' actions are ignored by the bookkeeping.
        rows = np.flatnonzero(self.active)
        features = featurizer(frames[rows])
        features = apply_latent(latent_transform, features, featurizer.text_aligned, self.generator)
        actions[rows] = np.clip(policy(features).float().numpy(), self.low, self.high)
        log = self.log
        if self.record:
            log["actions"].append(actions.copy())
            log["alive"].append(self.active.copy())
            if self.record_frames:
                log["frames"].append(frames[: self.record_frames].copy())
            if self.expert is not None:
                log["expert"].append(np.asarray(self.expert(), dtype=np.float32))
        self.obs, _, terminated, truncated, info = self.env.step(actions)
        failure = _failure_labels(info, trials)
        maneuver = _maneuver_labels(info, trials)
        newly_failed = self.active & (failure != "")
        self.failure_step[newly_failed] = step
        self.failure_reason[newly_failed] = failure[newly_failed]
        self.failure_maneuver[newly_failed] = maneuver[newly_failed]
        ended = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        self.active &= ~(newly_failed | ended)
        if self.record:
            log["ego"].append({k: np.asarray(v, dtype=np.float64) for k, v in info.get("ego", {}).items()})
            log["maneuvers"].append(maneuver.astype(str))

    def rollout(self) -> Rollout | None:
        if not self.record:
            return None
        log = self.log
        return Rollout(
            np.stack(log["actions"]),
            {k: np.stack([e[k] for e in log["ego"]]) for k in (log["ego"][0] if log["ego"] else {})},
            np.stack(log["maneuvers"]),
            np.stack(log["alive"]),
            np.stack(log["frames"]) if self.record_frames else None,
            np.stack(log["expert"]) if self.expert is not None else None,
        )


def _run_scenario(
    policy: DrivingPolicy,
    featurizer: Featurizer,
    blocks: list[_Trials],
    code: str,
    steps: int,
    latent_transform: LatentTransform | None,
    pool: ThreadPoolExecutor | None,
    on_step: Callable[[int], None],
) -> ScenarioResult:
    for step in range(1, steps + 1):
        on_step(step - 1)  # in the caller's thread, so callbacks never run concurrently
        live = [block for block in blocks if block.active.any()]
        if pool is None:
            for block in live:
                block.advance(step, policy, featurizer, latent_transform)
        else:  # the shards' threads meet again after every control step: the trials stay in lockstep
            for future in [pool.submit(b.advance, step, policy, featurizer, latent_transform) for b in live]:
                future.result()
        if not any(block.active.any() for block in blocks):
            break
    failure_step = np.concatenate([block.failure_step for block in blocks])
    soft = np.where(failure_step > 0, (failure_step - 1) / steps, 1.0)
    return ScenarioResult(
        code,
        np.concatenate([block.seeds for block in blocks]),
        soft,
        failure_step,
        np.concatenate([block.failure_reason for block in blocks]).astype(str),
        np.concatenate([block.failure_maneuver for block in blocks]).astype(str),
        steps,
        blocks[0].rollout() if len(blocks) == 1 else None,
    )


@contextmanager
def _shard_threads(shards: int) -> Iterator[ThreadPoolExecutor | None]:
    """A pool of one thread per shard, each with its share of torch's intra-op threads; None for one."""
    if shards == 1:
        yield None
        return
    threads = torch.get_num_threads()
    try:
        with ThreadPoolExecutor(
            shards, initializer=torch.set_num_threads, initargs=(max(1, threads // shards),)
        ) as pool:
            yield pool
    finally:
        torch.set_num_threads(threads)  # the pool's threads lowered the default later threads start with


def closed_loop(
    policy: DrivingPolicy,
    featurizer: Featurizer,
    scenarios: Sequence[Any],
    trials: int = 100,
    horizon_s: float = 20.0,
    latent_transform: LatentTransform | None = None,
    seed: int = 0,
    *,
    control_hz: float = 10.0,
    frame_size: tuple[int, int] = (96, 160),
    record: bool = False,
    record_frames: int = 0,
    should_stop: Callable[[], bool] | None = None,
    progress: Callable[[EvalProgress], None] | None = None,
    env_factory: EnvFactory = drive_world_factory,
    model_selection: bool = False,
    shards: int = 1,
) -> ClosedLoopResult:
    """Soft success of ``policy`` over ``trials`` lockstep trials per scenario (see module docstring).

    ``scenarios``: `Scenario` objects or scenario codes. ``frame_size`` must be the frame size the policy
    was trained on (`LoadedPolicy.frame_size`). ``should_stop`` is polled before every control step and
    raises `EvaluationCancelled`; ``progress`` receives an `EvalProgress` at the same points.

    ``shards`` > 1 splits each scenario's trials into that many contiguous blocks, each with its own
    env, advanced by its own thread with an equal share of torch's threads; the blocks meet after every
    control step. Every trial is the same episode as unsharded (its env is reset with the trial's seed
    and position, `VectorEnv`), and the results come back in trial order. It pays on a shared CPU:
    one-thread shards do not stall at the OpenMP barriers of a multi-thread batch when another process
    holds a core (3x beside a training job on 2 cores; about the same on a quiet host; the README's
    `bench.closed_loop` numbers). A random latent transform draws its own stream per shard (seeded
    ``seed + first trial``), so its draws depend on the sharding. Recording rollouts needs ``shards=1``.
    """
    if not scenarios:
        raise ValueError("scenarios must name at least one scenario")
    if horizon_s <= 0 or control_hz <= 0:
        raise ValueError(f"horizon_s and control_hz must be > 0, got {horizon_s} and {control_hz}")
    if not 0 <= record_frames <= trials or (record_frames and not record):
        raise ValueError(
            f"record_frames must be in [0, trials={trials}] and needs record=True, got {record_frames}"
        )
    if isinstance(shards, bool) or not isinstance(shards, int) or not 1 <= shards <= trials:
        raise ValueError(f"shards must be an int in [1, trials={trials}], got {shards!r}")
    if shards > 1 and record:
        raise ValueError(f"record needs shards=1 (rollouts are recorded per batch), got shards={shards}")
    (check_selection_seeds if model_selection else check_evaluation_seeds)(seed, trials)
    if latent_transform is not None and not featurizer.text_aligned:
        raise ValueError(f"latent_transform needs text-aligned features; method {featurizer.method!r} is not")
    steps = max(1, round(horizon_s * control_hz))
    policy.eval()
    started = time.perf_counter()
    results = []
    with _shard_threads(shards) as pool:
        for index, scenario in enumerate(scenarios):
            code = _scenario_code(scenario)

            def on_step(step: int, index: int = index, code: str = code) -> None:
                if should_stop is not None and should_stop():
                    raise EvaluationCancelled(
                        f"closed_loop cancelled in scenario {code} at step {step}/{steps}"
                    )
                if progress is not None:
                    progress(EvalProgress(code, index, len(scenarios), step, steps))

            envs: list[VectorEnv] = []
            try:
                blocks = []
                for positions in np.array_split(np.arange(trials), shards):
                    envs.append(env_factory(scenario, len(positions), horizon_s, control_hz, frame_size))
                    # A shard's envs are seeded as the unsharded batch's envs at the same positions.
                    options = {"env_index": positions.tolist()} if shards > 1 else None
                    generator = torch.Generator().manual_seed(seed + int(positions[0]))  # block 0: ``seed``
                    blocks.append(
                        _Trials(envs[-1], seed + positions, options, generator, record, record_frames)
                    )
                results.append(
                    _run_scenario(policy, featurizer, blocks, code, steps, latent_transform, pool, on_step)
                )
            finally:
                for env in envs:
                    close = getattr(env, "close", None)
                    if close is not None:
                        close()
    if progress is not None:
        progress(
            EvalProgress(_scenario_code(scenarios[-1]), len(scenarios) - 1, len(scenarios), steps, steps)
        )
    to_config = getattr(latent_transform, "to_config", None)
    return ClosedLoopResult(
        results,
        trials,
        horizon_s,
        control_hz,
        seed,
        time.perf_counter() - started,
        to_config() if to_config is not None else None,
    )


# --------------------------------------------------------------------------------------------------------
# replay


@dataclass(frozen=True)
class ReplayStats:
    """One maneuver's (or all frames') replay numbers; physical units."""

    frames: int
    curvature_mae: float  # |policy - expert|
    speed_mae: float
    agreement: (
        float  # fraction of frames with |curvature error| <= curvature_tol and |speed error| <= speed_tol
    )
    change_curvature: float | None = None  # mean |transformed - untransformed| (only with a transform)
    change_speed: float | None = None
    agreement_change: float | None = None  # transformed agreement - untransformed agreement


@dataclass
class ReplayResult:
    overall: ReplayStats
    by_maneuver: dict[str, ReplayStats]
    curvature_tol: float
    speed_tol: float
    actions: np.ndarray  # (N, 2) the (transformed) policy's actions
    baseline_actions: np.ndarray | None = None  # (N, 2) untransformed, only with a transform
    transform: dict[str, Any] | None = field(default=None)

    def to_dict(self) -> dict[str, Any]:
        def stats(s: ReplayStats) -> dict[str, Any]:
            return {k: v for k, v in s.__dict__.items() if v is not None}

        return {
            "overall": stats(self.overall),
            "by_maneuver": {k: stats(v) for k, v in self.by_maneuver.items()},
            "curvature_tol": self.curvature_tol,
            "speed_tol": self.speed_tol,
            "transform": self.transform,
        }


@torch.inference_mode()
def _predict(
    policy: DrivingPolicy, data: FeatureSet, transform: LatentTransform | None, seed: int, batch_size: int
) -> np.ndarray:
    generator = torch.Generator().manual_seed(seed)
    out = []
    for start in range(0, len(data), batch_size):
        grid = data.features[start : start + batch_size].float()
        out.append(policy(apply_latent(transform, grid, data.text_aligned, generator)).float().numpy())
    return np.concatenate(out)


def replay(
    policy: DrivingPolicy,
    dataset: FeatureSet | RolloutSet,
    latent_transform: LatentTransform | None = None,
    *,
    featurizer: Featurizer | None = None,
    seed: int = 0,
    batch_size: int = 256,
    curvature_tol: float = 0.01,
    speed_tol: float = 1.0,
) -> ReplayResult:
    """Open-loop policy on recorded frames vs the expert, per maneuver (see module docstring).

    A `RolloutSet` is featurized with ``featurizer`` first; pass a `FeatureSet` (`featurize_rollouts`
    with a cache) to pay for the foundation model once across many transforms.
    """
    if curvature_tol <= 0 or speed_tol <= 0:
        raise ValueError(f"curvature_tol and speed_tol must be > 0, got {curvature_tol} and {speed_tol}")
    if isinstance(dataset, RolloutSet):
        if featurizer is None:
            raise ValueError("featurizer is required when dataset is a RolloutSet (frames, not features)")
        dataset = featurize_rollouts(featurizer, dataset)
    if len(dataset) == 0:
        raise ValueError("dataset must hold at least one frame")
    policy.eval()
    expert = dataset.actions.float().numpy()
    actions = _predict(policy, dataset, latent_transform, seed, batch_size)
    baseline = _predict(policy, dataset, None, seed, batch_size) if latent_transform is not None else None

    def agree(pred: np.ndarray, rows: np.ndarray) -> float:
        error = np.abs(pred[rows] - expert[rows])
        return float(((error[:, 0] <= curvature_tol) & (error[:, 1] <= speed_tol)).mean())

    def stats(rows: np.ndarray) -> ReplayStats:
        error = np.abs(actions[rows] - expert[rows]).mean(0)
        base = {
            "frames": int(rows.sum()),
            "curvature_mae": float(error[0]),
            "speed_mae": float(error[1]),
            "agreement": agree(actions, rows),
        }
        if baseline is not None:
            change = np.abs(actions[rows] - baseline[rows]).mean(0)
            base.update(
                change_curvature=float(change[0]),
                change_speed=float(change[1]),
                agreement_change=base["agreement"] - agree(baseline, rows),
            )
        return ReplayStats(**base)

    maneuvers = np.asarray(dataset.maneuvers, dtype=str)
    by_maneuver = {
        m: stats(maneuvers == m)
        for m in dict.fromkeys([*MANEUVERS, *maneuvers.tolist()])
        if (maneuvers == m).any()
    }
    to_config = getattr(latent_transform, "to_config", None)
    return ReplayResult(
        stats(np.ones(len(dataset), dtype=bool)),
        by_maneuver,
        curvature_tol,
        speed_tol,
        actions,
        baseline,
        to_config() if to_config is not None else None,
    )
