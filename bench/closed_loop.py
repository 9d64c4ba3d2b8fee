"""Closed-loop evaluation speed: 100 trials x 20 s of one scenario, all trials in lockstep.

    python -m bench.closed_loop [--model mini] [--policy ours] [--trials 100] [--horizon 20] \
        [--threads 2] [--shards THREADS] [--shard-workers processes|threads] [--malloc tuned|default]

Target (issue 6): <= 180 s on 2 CPU cores with `mini` + the shipped `ours` policy. When the requested
policy is not shipped (or was trained for another model), the bench measures an *untrained* head of the
same shape on the requested model and says so in the table and the JSON: the cost is the same, only the
soft success is meaningless. The trials run as ``--shards`` lockstep blocks (default: one per thread,
each with one torch thread, each in a process of its own; `closed_loop(shards=..., shard_workers=...)`);
the stage times are summed over the shards, so with shards they add up to more than the wall time, and
the wall time includes starting the shard processes. Writes `bench/results/closed_loop.json`.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.machine import cpu_model
from da_engine.evaluate import closed_loop, drive_world_factory, shard_context
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.featurizers import Featurizer, build_featurizer
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.runtime import configure_cpu

RESULTS = Path(__file__).resolve().parent / "results"
TARGET_S = 180.0


# Per thread where the platform has it: in thread shards, the other shard's thread must not count.
RUSAGE_WHO = getattr(resource, "RUSAGE_THREAD", resource.RUSAGE_SELF)
USAGE = ("user_s", "system_s", "minor_page_faults")


def _thread_usage() -> tuple[float, float, int]:
    usage = resource.getrusage(RUSAGE_WHO)
    return usage.ru_utime, usage.ru_stime, usage.ru_minflt


class Stopwatch:
    """Accumulated wall time of one stage (env step, featurize, policy), summed over the shards, and
    the CPU time and minor page faults of the thread that ran it (what the allocator set-up changes).

    The totals live in shared memory, so the shard processes `closed_loop` starts add to them too.
    """

    def __init__(self) -> None:
        context = shard_context()  # the shard processes' own kind, or they could not inherit the totals
        self._lock = context.Lock()
        self._seconds = context.RawValue("d", 0.0)
        self._items = context.RawValue("q", 0)
        self._usage = context.RawArray("d", len(USAGE))

    @property
    def seconds(self) -> float:
        return self._seconds.value

    @property
    def items(self) -> int:
        return self._items.value

    @property
    def usage(self) -> dict[str, float]:
        return dict(zip(USAGE, self._usage, strict=True))

    def time(self, fn: Any, *args: Any, items: int = 0) -> Any:
        started, usage_before = time.perf_counter(), _thread_usage()
        try:
            return fn(*args)
        finally:
            elapsed = time.perf_counter() - started
            used = [after - before for after, before in zip(_thread_usage(), usage_before, strict=True)]
            with self._lock:
                self._seconds.value += elapsed
                self._items.value += items
                for index, value in enumerate(used):
                    self._usage[index] += value


class TimedFeaturizer(Featurizer):
    def __init__(self, inner: Featurizer, watch: Stopwatch) -> None:
        self.inner, self.watch = inner, watch
        self.method, self.text_aligned = inner.method, inner.text_aligned

    @property
    def frames(self) -> int:  # only trials still driving are featurized
        return self.watch.items

    def __call__(self, frames: Any) -> torch.Tensor:
        return self.watch.time(self.inner, frames, items=len(frames))

    def to_config(self) -> dict[str, Any]:
        return self.inner.to_config()


class TimedPolicy:
    def __init__(self, inner: DrivingPolicy, watch: Stopwatch) -> None:
        self.inner, self.watch = inner, watch

    def eval(self) -> TimedPolicy:
        self.inner.eval()
        return self

    def __call__(self, features: torch.Tensor) -> torch.Tensor:
        return self.watch.time(self.inner, features)


class TimedEnv:
    def __init__(self, inner: Any, watch: Stopwatch) -> None:
        self.inner, self.watch = inner, watch

    def __getattr__(self, name: str) -> Any:  # action space, scenarios, ... of the real env
        return getattr(self.inner, name)

    def reset(self, **kwargs: Any) -> Any:
        return self.watch.time(lambda: self.inner.reset(**kwargs))

    def step(self, actions: np.ndarray) -> Any:
        return self.watch.time(self.inner.step, actions)


class TimedEnvFactory:
    """`drive_world_factory` with timed envs (a class, not a closure: shard processes unpickle it)."""

    def __init__(self, watch: Stopwatch) -> None:
        self.watch = watch

    def __call__(self, *factory_args: Any) -> TimedEnv:
        return TimedEnv(drive_world_factory(*factory_args), self.watch)


def _policy_and_featurizer(model_id: str, policy_name: str) -> tuple[DrivingPolicy, Featurizer, str]:
    from da_engine.models import load_model

    model = load_model(model_id)
    try:
        loaded = load_policy(policy_name)
    except ValueError:
        loaded = None
    if loaded is not None and loaded.manifest.get("model_id") in (model_id, None):
        return loaded.policy, loaded.featurizer(model if loaded.method != "no_fm" else None), "trained"
    featurizer = build_featurizer(policy_name, model if policy_name != "no_fm" else None)
    probe = featurizer(np.zeros((1, 96, 160, 3), dtype=np.uint8))
    stem = "cnn" if policy_name == "no_fm" else "linear"
    config = PolicyConfig(in_dim=probe.shape[-1], grid=tuple(probe.shape[1:3]), stem=stem)
    return DrivingPolicy(config).eval(), featurizer, "untrained (shipped policy missing)"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m bench.closed_loop", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="mini")
    parser.add_argument("--policy", default="ours")
    parser.add_argument("--scenario", default="ID")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--horizon", type=float, default=20.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--shards", type=int, help="blocks of trials, one thread or process each (default: --threads)"
    )
    parser.add_argument(
        "--shard-workers",
        choices=("processes", "threads"),
        default="processes",
        help="what steps the shards (closed_loop's shard_workers; default processes)",
    )
    parser.add_argument(
        "--malloc",
        choices=("tuned", "default"),
        default="tuned",
        help="glibc allocator: tuned as every entry point runs it (da_engine.runtime), or glibc's default",
    )
    parser.add_argument("--out", default=str(RESULTS / "closed_loop.json"))
    args = parser.parse_args(argv)
    configure_cpu(args.threads, tune_malloc=args.malloc == "tuned")
    shards = args.threads if args.shards is None else args.shards

    policy, featurizer, policy_state = _policy_and_featurizer(args.model, args.policy)
    watches = {"env": Stopwatch(), "featurize": Stopwatch(), "policy": Stopwatch()}

    timed_featurizer = TimedFeaturizer(featurizer, watches["featurize"])
    step_calls: list[Any] = []
    started = time.perf_counter()
    result = closed_loop(
        TimedPolicy(policy, watches["policy"]),
        timed_featurizer,
        [args.scenario],
        trials=args.trials,
        horizon_s=args.horizon,
        env_factory=TimedEnvFactory(watches["env"]),
        shards=shards,
        shard_workers=args.shard_workers,
        progress=step_calls.append,
    )
    wall = time.perf_counter() - started
    steps = len(step_calls) - 1  # progress is called before every control step and once at the end
    # Failed trials stop being featurized, so a policy that crashes early looks fast. The projection
    # charges every trial's every step at the measured per-frame cost (the env already steps them all),
    # in thread-seconds, and scales the wall time by how much more work that is.
    all_frames = args.trials * result.scenarios[0].horizon_steps
    per_frame = (watches["featurize"].seconds + watches["policy"].seconds) / max(timed_featurizer.frames, 1)
    projected_work = (
        watches["env"].seconds * all_frames / max(args.trials * steps, 1) + per_frame * all_frames
    )
    projected = wall * projected_work / max(sum(w.seconds for w in watches.values()), 1e-9)
    report = {
        "bench": "closed_loop",
        "model": args.model,
        "policy": args.policy,
        "policy_state": policy_state,
        "scenario": args.scenario,
        "trials": args.trials,
        "horizon_s": args.horizon,
        "control_steps_run": steps,
        "threads": args.threads,
        "shards": shards,
        "shard_workers": args.shard_workers,
        "malloc": args.malloc,
        "wall_s": round(wall, 2),
        "target_s": TARGET_S,
        "meets_target": wall <= TARGET_S if (args.trials, args.horizon) == (100, 20.0) else None,
        "stage_s": {name: round(w.seconds, 2) for name, w in watches.items()},
        # What the allocator set-up changes (da_engine.runtime): faults in fresh pages, kernel time; of
        # the threads that ran the stages, wherever they ran (start-up and imports not counted).
        "stage_cpu": {
            name: round(sum(w.usage[name] for w in watches.values()), 1 if name.endswith("_s") else None)
            for name in USAGE
        },
        "ms_per_step": {name: round(1000 * w.seconds / max(steps, 1), 1) for name, w in watches.items()},
        "frames_featurized": timed_featurizer.frames,
        "frames_if_all_survive": all_frames,
        "projected_all_survive_s": round(projected, 1),
        "soft_success": round(result.mean, 4),
        "soft_success_ci95": [round(v, 4) for v in result.interval()],
        "failures_by_maneuver": result.failures_by_maneuver,
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpu": cpu_model(),
        },
    }
    print(
        f"closed_loop: {args.trials} trials x {args.horizon:g} s, model={args.model}, policy={args.policy} "
        f"[{policy_state}], {args.threads} threads, {shards} shards ({args.shard_workers}), "
        f"malloc {args.malloc}"
    )
    print(f"{'stage':<12}{'total s':>10}{'ms/step':>10}")
    for name in watches:
        print(f"{name:<12}{report['stage_s'][name]:>10.2f}{report['ms_per_step'][name]:>10.1f}")
    verdict = {True: "PASS", False: "FAIL", None: "n/a (target is for 100 trials x 20 s)"}[
        report["meets_target"]
    ]
    print(f"{'wall':<12}{wall:>10.2f}   target <= {TARGET_S:.0f} s: {verdict}")
    low, high = report["soft_success_ci95"]
    print(f"soft success {result.mean:.3f} (95 % interval {low:.3f}-{high:.3f}) over {steps} control steps")
    cpu = report["stage_cpu"]
    print(
        f"stages' threads: user {cpu['user_s']} s, system {cpu['system_s']} s, "
        f"{cpu['minor_page_faults']} minor page faults (malloc {args.malloc})"
    )
    print(
        f"featurized {timed_featurizer.frames} of {all_frames} frames; if every trial drove the whole "
        f"horizon: about {projected:.0f} s"
    )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__":
    main()
