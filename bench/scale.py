"""Campaign throughput by executor: local worker processes at 1 and 2 workers and Ray at 2 CPUs, on the
same small campaign of CPU-bound jobs, and what Ray adds per job.

    python -m bench.scale [--concepts 4] [--trials 8] [--trial-cpu-s 0.05] [--skip-ray]

Each configuration is its own `dalab serve` subprocess with the embedded defaults (SQLite in a scratch
directory), the random-init `clip-tiny` model and the CPU-bound runner of `bench.scale_plugin` (each
trial burns `--trial-cpu-s` of CPU time). A warm-up campaign starts the workers or actors and loads
the model in them; then the measured campaign: `--concepts` explicit concepts -> 2^N - 1 subset jobs
plus the image-features baseline, `--trials` trials each.

- jobs/s: evaluation jobs over the span from the first one's start to the last one's finish (the jobs
  table's started_at / finished_at), so server start-up and planning are not counted.
- overhead/job: slots x span / jobs - CPU work per job, i.e. what a slot spends per job beyond the
  job itself: claim, dispatch, heartbeats, the result write (and for Ray: task submission, transfer).
  CPU contention lands here too, so on a machine shared with other work it is an upper bound.
- a short campaign (1 trial a job) beside it: there overhead/job is most of the time per job.
- Ray overhead/job: Ray's overhead/job minus that of 2 local workers (same slots, same jobs).

Writes bench/results/scale.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.scale_plugin import TRIAL_CPU_ENV
from bench.service import machine, write_result
from service.client import Client
from service.demo import LocalServer

RESULTS = Path(__file__).resolve().parent / "results"
CONCEPTS = ("road", "car", "tree", "sky", "house", "grass", "fence", "pole")
WARMUP_CONCEPTS = ["lane marking", "building", "traffic light"]  # other keys: nothing reused later


def run_campaign(lab: Client, concepts: list[str], trials: int, seed: int) -> Any:
    campaign = lab.create_campaign(
        kind="debug", concepts=concepts, trials=trials, horizon_s=1.0, seed=seed, filter_unmatched=False
    )
    done = lab.wait(campaign.id, progress=False, timeout_s=900)
    if done.status != "succeeded":
        raise RuntimeError(f"campaign {done.id} ended {done.status}: {done.error}")
    return done


def campaign_timing(lab: Client, campaign_id: int, slots: int, work_s: float) -> dict[str, Any]:
    jobs = [j for j in lab.jobs(campaign_id) if j.kind == "swap_eval"]
    starts = [j.started_at for j in jobs if j.started_at is not None]
    ends = [j.finished_at for j in jobs if j.finished_at is not None]
    span_s = (max(ends) - min(starts)).total_seconds()
    return {
        "jobs": len(jobs),
        "processes_used": len({r.provenance.get("pid") for r in lab.results(campaign_id)}),
        "work_s_per_job": work_s,
        "span_s": span_s,
        "jobs_per_s": len(jobs) / span_s,
        "overhead_ms_per_job": 1000 * (slots * span_s / len(jobs) - work_s),
    }


def measure(executor: str, slots: int, args: argparse.Namespace, workdir: Path) -> list[dict[str, Any]]:
    """The CPU-bound campaign (`--trials` trials a job) and a short one (1 trial a job: mostly overhead)."""
    data = workdir / f"{executor}-{slots}"
    data.mkdir()
    env = {
        "DA_RUNNER_PLUGINS": "bench.scale_plugin",
        TRIAL_CPU_ENV: str(args.trial_cpu_s),
        "DA_MODEL_ID": "random:clip-tiny",
    }
    concepts = list(CONCEPTS[: args.concepts])
    started = time.monotonic()
    rows = []
    with (
        LocalServer.start(data, data / "server.log", executor=executor, workers=slots, env=env) as server,
        Client(server.url, server.api_key, timeout_s=120) as lab,
    ):
        run_campaign(lab, WARMUP_CONCEPTS, trials=1, seed=1)
        warm_s = time.monotonic() - started
        for name, trials, seed in (("cpu", args.trials, 2), ("short", 1, 3)):
            done = run_campaign(lab, concepts, trials=trials, seed=seed)
            timing = campaign_timing(lab, done.id, slots, trials * args.trial_cpu_s)
            rows.append(
                {"executor": executor, "slots": slots, "campaign": name, **timing, "warmup_s": warm_s}
            )
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--concepts", type=int, default=4, help=f"1..{len(CONCEPTS)}: 2^N jobs")
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--trial-cpu-s", type=float, default=0.05)
    parser.add_argument("--skip-ray", action="store_true", help="measure the local executor only")
    parser.add_argument("--output", type=Path, default=RESULTS / "scale.json")
    args = parser.parse_args(argv)
    if not 1 <= args.concepts <= len(CONCEPTS):
        parser.error(f"--concepts: choose 1..{len(CONCEPTS)}, got {args.concepts}")
    if args.trials < 1 or args.trial_cpu_s <= 0:
        parser.error("--trials must be >= 1 and --trial-cpu-s > 0")
    configs = [("local", 1), ("local", 2)]
    ray_note = None
    if args.skip_ray:
        ray_note = "skipped (--skip-ray)"
    elif importlib.util.find_spec("ray") is None:
        ray_note = "skipped: the ray extra is not installed (pip install '.[ray]')"
    else:
        configs.append(("ray", 2))
    host = machine()  # before the runs: their own load is not the machine's
    with tempfile.TemporaryDirectory(prefix="dalab-bench-scale-") as tmp:
        runs = [row for executor, slots in configs for row in measure(executor, slots, args, Path(tmp))]
    by_key = {(r["executor"], r["slots"], r["campaign"]): r for r in runs}
    ray_overhead = None
    if ("ray", 2, "short") in by_key:
        ray_overhead = {
            name: by_key[("ray", 2, name)]["overhead_ms_per_job"]
            - by_key[("local", 2, name)]["overhead_ms_per_job"]
            for name in ("cpu", "short")
        }
    result = {
        "benchmark": "scale",
        "machine": host,
        "campaign": {"concepts": args.concepts, "trials": args.trials, "trial_cpu_s": args.trial_cpu_s},
        "runs": runs,
        "ray_overhead_ms_per_job": ray_overhead,
        "ray": ray_note or "measured",
    }
    columns = ("executor", "slots", "campaign", "jobs", "work_s_per_job", "span_s", "jobs_per_s")
    print(" ".join(f"{c:>14}" for c in (*columns, "overhead_ms_per_job", "processes_used")))
    for r in runs:
        cells = [f"{r[c]:>14.2f}" if isinstance(r[c], float) else f"{r[c]:>14}" for c in columns]
        print(" ".join(cells), f"{r['overhead_ms_per_job']:>19.1f}", f"{r['processes_used']:>14}")
    if ray_overhead is not None:
        print(
            "Ray overhead per job vs 2 local workers: "
            + ", ".join(f"{name} campaign {ms:+.1f} ms" for name, ms in ray_overhead.items())
        )
    else:
        print(f"Ray: {ray_note}")
    print(f"load average at start: {host['load_average']}")
    write_result(args.output, result)
    return result


if __name__ == "__main__":
    main()
