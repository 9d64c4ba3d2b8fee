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

import contextlib
import multiprocessing
import multiprocessing.connection
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any, Literal, Protocol

import numpy as np
import torch

from da_engine.policy.data import FeatureSet, RolloutSet, featurize_rollouts
from da_engine.policy.featurizers import Featurizer, LatentTransform, apply_latent
from da_engine.policy.memory import ObstacleMemory, memory_for, refuse_memory
from da_engine.policy.network import ACTION_NAMES, DrivingPolicy
from da_engine.policy.seeds import check_evaluation_seeds, check_selection_seeds
from da_engine.runtime import allocator_tuned, tune_allocator

MANEUVERS = ("lane_stable", "avoidance", "recovery")
ShardWorkers = Literal["threads", "processes"]
SHARDS_HELP = (
    "run each scenario's trials as this many blocks, one process each with an equal share of the torch "
    "threads (faster on a few cores, much faster on a shared CPU; a random latent transform's draws "
    "depend on it; default 1)"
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
    scenario: Any,
    num_envs: int,
    horizon_s: float,
    control_hz: float,
    frame_size: tuple[int, int],
    *,
    render_labels: bool = False,
) -> VectorEnv:
    """Default env: a DriveWorld of ``num_envs`` copies of one scenario (object, code or paper row label);
    ``render_labels`` also renders label maps (``info["labels"]``; bind it with `functools.partial`)."""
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
        render_labels=render_labels,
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


def bootstrap_interval(
    per_trial: Sequence[np.ndarray], level: float = 0.95, resamples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean over groups of each group's mean soft success.

    ``per_trial``: one array of per-trial soft success per group (a scenario's trials). Each group is
    resampled on its own, so a mean over paper rows gets the interval its trial counts allow. Soft success
    is 1 for most trials and low for the few that fail: the interval is what tells 0.972 from 0.98 (or
    not) at 100 trials. Seeded, so a report is reproducible.
    """
    if not per_trial or any(len(trials) == 0 for trials in per_trial):
        raise ValueError("per_trial must hold at least one non-empty group of trials")
    if not 0 < level < 1 or resamples < 1:
        raise ValueError(f"level must be in (0, 1) and resamples >= 1, got {level}, {resamples}")
    rng = np.random.default_rng(seed)
    means = np.zeros(resamples)
    for trials in per_trial:
        values = np.asarray(trials, dtype=np.float64)
        chunk = max(1, 1_000_000 // len(values))  # index draws of about 8 MB at a time, whatever the trials
        for start in range(0, resamples, chunk):
            count = min(chunk, resamples - start)
            means[start : start + count] += values[rng.integers(0, len(values), (count, len(values)))].mean(1)
    low, high = np.quantile(means / len(per_trial), [(1 - level) / 2, (1 + level) / 2])
    return float(low), float(high)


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

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """Bootstrap interval of the mean soft success (`bootstrap_interval`)."""
        return bootstrap_interval([self.soft_success], level)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "soft_success": self.mean,
            "soft_success_ci95": list(self.interval()),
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

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """Bootstrap interval of `mean`, each scenario's trials resampled on their own."""
        return bootstrap_interval([r.soft_success for r in self.scenarios], level)

    def to_dict(self) -> dict[str, Any]:
        return {
            "soft_success": self.mean,
            "soft_success_ci95": list(self.interval()),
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


@dataclass
class _Outcome:
    """What one block of trials reports back when its scenario is done."""

    seeds: np.ndarray
    failure_step: np.ndarray
    failure_reason: np.ndarray
    failure_maneuver: np.ndarray
    rollout: Rollout | None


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
        memory: ObstacleMemory | None = None,
    ) -> None:
        self.env, self.seeds, self.generator, self.memory = env, seeds, generator, memory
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
        chosen = policy(features) if self.memory is None else self.memory.act(policy, features, rows)
        actions[rows] = np.clip(chosen.float().numpy(), self.low, self.high)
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

    def outcome(self) -> _Outcome:
        return _Outcome(
            self.seeds, self.failure_step, self.failure_reason, self.failure_maneuver, self.rollout()
        )


@dataclass(frozen=True)
class _Plan:
    """Everything a block of trials needs that is the same for every scenario and shard of one call."""

    policy: DrivingPolicy
    featurizer: Featurizer
    latent_transform: LatentTransform | None
    env_factory: EnvFactory
    trials: int
    shards: int
    threads_per_shard: int
    horizon_s: float
    control_hz: float
    frame_size: tuple[int, int]
    seed: int
    record: bool
    record_frames: int

    def positions(self) -> list[np.ndarray]:
        """Each shard's trial positions: contiguous blocks, in trial order."""
        return np.array_split(np.arange(self.trials), self.shards)


class _LocalBlocks:
    """Blocks of trials stepped in this process in lockstep: one inline, or several by one thread each."""

    def __init__(self, plan: _Plan, positions: list[np.ndarray]) -> None:
        self.plan, self.positions = plan, positions
        self.envs: list[VectorEnv] = []
        self.pool = (
            ThreadPoolExecutor(
                len(positions), initializer=torch.set_num_threads, initargs=(plan.threads_per_shard,)
            )
            if len(positions) > 1
            else None
        )

    def run(self, scenario: Any, steps: int, on_step: Callable[[int], None]) -> list[_Outcome]:
        """The blocks' outcomes in trial order. ``on_step(k)`` runs before control step k + 1."""
        plan = self.plan
        blocks = []
        try:
            for positions in self.positions:
                self.envs.append(
                    plan.env_factory(
                        scenario, len(positions), plan.horizon_s, plan.control_hz, plan.frame_size
                    )
                )
                # A shard's envs are seeded as the unsharded batch's envs at the same positions.
                options = {"env_index": positions.tolist()} if plan.shards > 1 else None
                generator = torch.Generator().manual_seed(plan.seed + int(positions[0]))  # block 0: ``seed``
                blocks.append(
                    _Trials(
                        self.envs[-1],
                        plan.seed + positions,
                        options,
                        generator,
                        plan.record,
                        plan.record_frames,
                        memory_for(plan.policy, len(positions)),
                    )
                )
            for step in range(1, steps + 1):
                on_step(step - 1)  # in the caller's thread, so callbacks never run concurrently
                self._advance([block for block in blocks if block.active.any()], step)
                if not any(block.active.any() for block in blocks):
                    break
            return [block.outcome() for block in blocks]
        finally:
            self.close_envs()

    def _advance(self, live: list[_Trials], step: int) -> None:
        plan = self.plan
        if self.pool is None:
            for block in live:
                block.advance(step, plan.policy, plan.featurizer, plan.latent_transform)
            return
        # The shards' threads meet again after every control step: the trials stay in lockstep.
        futures = [
            self.pool.submit(b.advance, step, plan.policy, plan.featurizer, plan.latent_transform)
            for b in live
        ]
        for future in futures:
            future.result()

    def close_envs(self) -> None:
        envs, self.envs = self.envs, []
        for env in envs:
            close = getattr(env, "close", None)
            if close is not None:
                close()

    def shutdown(self) -> None:
        self.close_envs()
        if self.pool is not None:
            self.pool.shutdown()


class _Stopped(Exception):
    """The parent of a shard process ended the run (cancelled, or another shard failed)."""


def _shard_process_main(
    connection: Connection, plan: _Plan | None, positions: np.ndarray, tuned: bool
) -> None:
    """A shard process: its block of each scenario's trials, run as fast as it goes.

    Receives the plan first where it did not come as an argument (`_ProcessBlocks`), then ``(scenario,
    steps)`` per scenario; sends ``("step", k)`` after each control step k, then ``("done", outcomes)``,
    or ``("error", exception, traceback)``. None, received at any time (it is polled between control
    steps), ends the run and the process.
    """
    if plan is None:
        try:
            plan = connection.recv()
        except EOFError:  # the parent went away before sending it
            return
    torch.set_num_threads(plan.threads_per_shard)
    if tuned:  # the same allocator as the parent's (`da_engine.runtime`): a mallopt is per process
        tune_allocator()
    blocks = _LocalBlocks(plan, [positions])

    def report(step: int) -> None:
        if connection.poll():  # the one thing the parent sends during a run is None: stop
            raise _Stopped
        if step:
            connection.send(("step", step))

    try:
        while (command := connection.recv()) is not None:
            scenario, steps = command
            try:
                connection.send(("done", blocks.run(scenario, steps, report)))
            except _Stopped:
                return
            except Exception as error:  # reported to the parent, which raises it
                trace = traceback.format_exc()
                try:
                    connection.send(("error", error, trace))
                except Exception:  # an exception that does not pickle still reaches the parent as text
                    connection.send(("error", RuntimeError(f"{type(error).__name__}: {error}"), trace))
    except (EOFError, KeyboardInterrupt):  # the parent went away or was interrupted
        pass
    finally:
        blocks.shutdown()


def _launch_shard(
    context: multiprocessing.context.BaseContext, plan: _Plan, positions: np.ndarray, plan_as_argument: bool
) -> tuple[Connection, BaseProcess]:
    """A started shard process and the parent's end of its pipe; the plan as its argument or sent after."""
    parent, child = context.Pipe()
    process = context.Process(
        target=_shard_process_main,
        args=(child, plan if plan_as_argument else None, positions, allocator_tuned()),
        name=f"closed_loop-shard-{int(positions[0])}",
        daemon=True,
    )
    try:
        process.start()
    except BaseException:
        parent.close()
        raise
    finally:
        child.close()
    if not plan_as_argument:
        parent.send(plan)
    return parent, process


def shard_context() -> multiprocessing.context.BaseContext:
    """Where shard processes come from: a fork server that has imported this module (and with it torch
    and the models) once per parent process, so a call's processes start in a fraction of a second
    instead of importing everything again (5-7 s on 2 cores); spawn where there is no fork server.
    Never a plain fork of the caller: its OpenMP and other threads would not survive it."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["da_engine.evaluate"])  # and with it torch and the model code
    return context


class _ProcessBlocks:
    """The shards as spawned processes, each running its own block of trials (`_shard_process_main`).

    Unlike threads, the processes do not meet after every control step: each runs its block as fast as
    it goes, and this process calls ``on_step(k)`` once every shard has driven k steps. Two shards in
    lockstep run their matrix products at the same moments and slow each other down (both cores'
    featurizing at once ran 15-25 % slower a step than one alone); running free, one featurizes while
    the other steps its world. The policy, featurizer and latent transform are sent once per call;
    tensors go through shared memory (torch's multiprocessing pickler), so a shard process holds no
    copy of the weights.
    """

    def __init__(self, plan: _Plan) -> None:
        context = shard_context()
        self.connections: list[Connection] = []
        self.processes: list[BaseProcess] = []
        # The plan goes as a start argument, the one way for what only inheritance may pass (a lock, a
        # shared counter: the benches' stopwatches). A fork server's start passes at most 252 file
        # descriptors, one per shared tensor, fewer than a CLIP-B/16 holds, or `mini` once its text tower
        # has run; such a plan goes through each shard's pipe after its start instead.
        as_argument = True
        try:
            for positions in plan.positions():
                try:
                    parent, process = _launch_shard(context, plan, positions, as_argument)
                except ValueError as error:  # raised before anything was forked
                    if not as_argument or "too many fds" not in str(error):
                        raise
                    as_argument = False  # for this shard and the ones after it
                    parent, process = _launch_shard(context, plan, positions, as_argument)
                self.connections.append(parent)
                self.processes.append(process)
        except BaseException:
            self.shutdown()
            raise

    def _receive(self, shard: int) -> tuple[str, Any]:
        try:
            kind, *value = self.connections[shard].recv()
        except EOFError:
            process = self.processes[shard]
            process.join(timeout=1)
            raise RuntimeError(
                f"closed_loop shard process {process.name} died (exit code {process.exitcode})"
            ) from None
        if kind == "error":
            error, trace = value
            error.add_note(f"raised in closed_loop shard process {self.processes[shard].name}:\n{trace}")
            raise error
        return kind, value[0]

    def run(self, scenario: Any, steps: int, on_step: Callable[[int], None]) -> list[_Outcome]:
        """The shards' outcomes in trial order. ``on_step(k)`` runs once every shard has driven k steps."""
        on_step(0)
        for connection in self.connections:
            connection.send((scenario, steps))
        driven = [0] * len(self.connections)
        outcomes: list[list[_Outcome] | None] = [None] * len(self.connections)
        announced = 0
        while any(outcome is None for outcome in outcomes):
            ready = multiprocessing.connection.wait(
                [c for c, outcome in zip(self.connections, outcomes, strict=True) if outcome is None]
            )
            for connection in ready:
                shard = self.connections.index(connection)  # type: ignore[arg-type]
                kind, value = self._receive(shard)
                if kind == "step":
                    driven[shard] = value
                else:  # done: its trials have all ended
                    outcomes[shard], driven[shard] = value, steps
            while announced < min(min(driven), steps - 1) and any(outcome is None for outcome in outcomes):
                announced += 1
                on_step(announced)
        return [outcome for shard in outcomes for outcome in shard or ()]

    def shutdown(self) -> None:
        """End every shard process (they close their envs); kill one that does not end in 10 s."""
        for connection in self.connections:
            with contextlib.suppress(OSError):  # the process is gone already (BrokenPipeError)
                connection.send(None)
        for process in self.processes:
            process.join(timeout=10)
            if process.is_alive():
                process.kill()
                process.join()
        for connection in self.connections:
            connection.close()


def _run_scenario(
    blocks: _LocalBlocks | _ProcessBlocks, scenario: Any, steps: int, on_step: Callable[[int], None]
) -> ScenarioResult:
    outcomes = blocks.run(scenario, steps, on_step)
    failure_step = np.concatenate([o.failure_step for o in outcomes])
    soft = np.where(failure_step > 0, (failure_step - 1) / steps, 1.0)
    return ScenarioResult(
        _scenario_code(scenario),
        np.concatenate([o.seeds for o in outcomes]),
        soft,
        failure_step,
        np.concatenate([o.failure_reason for o in outcomes]).astype(str),
        np.concatenate([o.failure_maneuver for o in outcomes]).astype(str),
        steps,
        outcomes[0].rollout if len(outcomes) == 1 else None,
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
    shards: int = 1,
    shard_workers: ShardWorkers = "threads",
) -> ClosedLoopResult:
    """Soft success of ``policy`` over ``trials`` lockstep trials per scenario (see module docstring).

    ``scenarios``: `Scenario` objects or scenario codes. ``frame_size`` must be the frame size the policy
    was trained on (`LoadedPolicy.frame_size`). ``should_stop`` is polled before every control step and
    raises `EvaluationCancelled`; ``progress`` receives an `EvalProgress` at the same points.

    ``shards`` > 1 splits each scenario's trials into that many contiguous blocks, each with its own
    env and an equal share of torch's threads. Every trial is the same episode as unsharded (its env is
    reset with the trial's seed and position, `VectorEnv`), and the results come back in trial order.
    ``shard_workers`` says what steps the blocks: "threads" of this process, which meet after every
    control step (anything goes: closures, a model shared on one GPU), or "processes" started for the
    call (`shard_context`), which run free (faster on CPUs, see `_ProcessBlocks`; the policy,
    featurizer, latent transform and ``env_factory`` must pickle; ``progress``/``should_stop`` run here,
    once every shard has driven a step; the first such call in a process also starts the fork server,
    4-5 s on 2 cores, later calls' processes start in well under a second). Sharding
    pays on a shared CPU: one-thread shards do not stall at the OpenMP barriers of a multi-thread batch
    when another process holds a core (3x beside a training job on 2 cores; see the README's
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
    if shard_workers not in ("threads", "processes"):
        raise ValueError(f"shard_workers must be 'threads' or 'processes', got {shard_workers!r}")
    if shards > 1 and record:
        raise ValueError(f"record needs shards=1 (rollouts are recorded per batch), got shards={shards}")
    (check_selection_seeds if model_selection else check_evaluation_seeds)(seed, trials)
    if latent_transform is not None and not featurizer.text_aligned:
        raise ValueError(f"latent_transform needs text-aligned features; method {featurizer.method!r} is not")
    steps = max(1, round(horizon_s * control_hz))
    policy.eval()
    plan = _Plan(
        policy,
        featurizer,
        latent_transform,
        env_factory,
        trials,
        shards,
        max(1, torch.get_num_threads() // shards),
        horizon_s,
        control_hz,
        frame_size,
        seed,
        record,
        record_frames,
    )
    started = time.perf_counter()
    results = []
    blocks = (
        _ProcessBlocks(plan)
        if shards > 1 and shard_workers == "processes"
        else _LocalBlocks(plan, plan.positions())
    )
    caller_threads = torch.get_num_threads()
    try:
        for index, scenario in enumerate(scenarios):
            code = _scenario_code(scenario)

            def on_step(step: int, index: int = index, code: str = code) -> None:
                if should_stop is not None and should_stop():
                    raise EvaluationCancelled(
                        f"closed_loop cancelled in scenario {code} at step {step}/{steps}"
                    )
                if progress is not None:
                    progress(EvalProgress(code, index, len(scenarios), step, steps))

            results.append(_run_scenario(blocks, scenario, steps, on_step))
    finally:
        blocks.shutdown()
        torch.set_num_threads(caller_threads)  # a shard thread lowered the default later threads start with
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
    refuse_memory(policy, "replay scores recorded frames one at a time; drive it with closed_loop")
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
