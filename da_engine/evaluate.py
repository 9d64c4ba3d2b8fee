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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from da_engine.policy.data import FeatureSet, RolloutSet, featurize_rollouts
from da_engine.policy.featurizers import Featurizer, LatentTransform, apply_latent
from da_engine.policy.network import ACTION_NAMES, DrivingPolicy
from da_engine.policy.seeds import check_evaluation_seeds, check_selection_seeds

MANEUVERS = ("lane_stable", "avoidance", "recovery")


class EvaluationCancelled(RuntimeError):
    """Raised when ``should_stop()`` returned True between two control steps."""


class VectorEnv(Protocol):
    """The slice of the DriveWorld (gymnasium vector env) contract evaluation relies on."""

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


@torch.inference_mode()
def _run_scenario(
    policy: DrivingPolicy,
    featurizer: Featurizer,
    env: VectorEnv,
    code: str,
    trials: int,
    steps: int,
    latent_transform: LatentTransform | None,
    seed: int,
    record: bool,
    record_frames: int,
    on_step: Callable[[int], None],
) -> ScenarioResult:
    generator = torch.Generator().manual_seed(seed)
    # One reset seed per trial: trial i is the same episode whatever the batch around it.
    obs, info = env.reset(seed=[seed + i for i in range(trials)])
    active = np.ones(trials, dtype=bool)  # not yet failed or ended
    failure_step = np.zeros(trials, dtype=np.int64)
    failure_reason = np.full(trials, "", dtype=object)
    failure_maneuver = np.full(trials, "", dtype=object)
    log: dict[str, list[Any]] = {
        "actions": [],
        "ego": [],
        "maneuvers": [],
        "alive": [],
        "frames": [],
        "expert": [],
    }
    expert = getattr(env, "expert_action", None) if record else None
    space = getattr(env, "single_action_space", None)
    low, high = (space.low, space.high) if space is not None else (-np.inf, np.inf)
    for step in range(1, steps + 1):
        on_step(step - 1)
        frames = np.asarray(obs["rgb"] if isinstance(obs, dict) else obs)
        actions = np.zeros((trials, len(ACTION_NAMES)), dtype=np.float32)
        # Only trials still driving are featurized: the others' actions are ignored by the bookkeeping.
        rows = np.flatnonzero(active)
        features = featurizer(frames[rows])
        features = apply_latent(latent_transform, features, featurizer.text_aligned, generator)
        actions[rows] = np.clip(policy(features).float().numpy(), low, high)
        if record:
            log["actions"].append(actions.copy())
            log["alive"].append(active.copy())
            if record_frames:
                log["frames"].append(frames[:record_frames].copy())
            if expert is not None:
                log["expert"].append(np.asarray(expert(), dtype=np.float32))
        obs, _, terminated, truncated, info = env.step(actions)
        failure = _failure_labels(info, trials)
        maneuver = _maneuver_labels(info, trials)
        newly_failed = active & (failure != "")
        failure_step[newly_failed] = step
        failure_reason[newly_failed] = failure[newly_failed]
        failure_maneuver[newly_failed] = maneuver[newly_failed]
        active &= ~(newly_failed | np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool))
        if record:
            log["ego"].append({k: np.asarray(v, dtype=np.float64) for k, v in info.get("ego", {}).items()})
            log["maneuvers"].append(maneuver.astype(str))
        if not active.any():
            break
    soft = np.where(failure_step > 0, (failure_step - 1) / steps, 1.0)
    rollout = None
    if record:
        rollout = Rollout(
            np.stack(log["actions"]),
            {k: np.stack([e[k] for e in log["ego"]]) for k in (log["ego"][0] if log["ego"] else {})},
            np.stack(log["maneuvers"]),
            np.stack(log["alive"]),
            np.stack(log["frames"]) if record_frames else None,
            np.stack(log["expert"]) if expert is not None else None,
        )
    return ScenarioResult(
        code,
        np.arange(seed, seed + trials),
        soft,
        failure_step,
        failure_reason.astype(str),
        failure_maneuver.astype(str),
        steps,
        rollout,
    )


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
) -> ClosedLoopResult:
    """Soft success of ``policy`` over ``trials`` lockstep trials per scenario (see module docstring).

    ``scenarios``: `Scenario` objects or scenario codes. ``frame_size`` must be the frame size the policy
    was trained on (`LoadedPolicy.frame_size`). ``should_stop`` is polled before every control step and
    raises `EvaluationCancelled`; ``progress`` receives an `EvalProgress` at the same points.
    """
    if not scenarios:
        raise ValueError("scenarios must name at least one scenario")
    if horizon_s <= 0 or control_hz <= 0:
        raise ValueError(f"horizon_s and control_hz must be > 0, got {horizon_s} and {control_hz}")
    if not 0 <= record_frames <= trials or (record_frames and not record):
        raise ValueError(
            f"record_frames must be in [0, trials={trials}] and needs record=True, got {record_frames}"
        )
    (check_selection_seeds if model_selection else check_evaluation_seeds)(seed, trials)
    if latent_transform is not None and not featurizer.text_aligned:
        raise ValueError(f"latent_transform needs text-aligned features; method {featurizer.method!r} is not")
    steps = max(1, round(horizon_s * control_hz))
    policy.eval()
    started = time.perf_counter()
    results = []
    for index, scenario in enumerate(scenarios):
        code = _scenario_code(scenario)

        def on_step(step: int, index: int = index, code: str = code) -> None:
            if should_stop is not None and should_stop():
                raise EvaluationCancelled(f"closed_loop cancelled in scenario {code} at step {step}/{steps}")
            if progress is not None:
                progress(EvalProgress(code, index, len(scenarios), step, steps))

        env = env_factory(scenario, trials, horizon_s, control_hz, frame_size)
        try:
            results.append(
                _run_scenario(
                    policy,
                    featurizer,
                    env,
                    code,
                    trials,
                    steps,
                    latent_transform,
                    seed,
                    record,
                    record_frames,
                    on_step,
                )
            )
        finally:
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
