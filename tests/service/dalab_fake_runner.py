"""A deterministic stand-in for the closed-loop evaluation (see dalab_test_plugin for subprocesses).

It tests the queue, workers and orchestration, not the engine: the score of a subset job is a fixed
function of its concepts (road matters most, then car), and each "trial" sleeps DA_TEST_TRIAL_S
seconds and passes a trial boundary, so cancellation and SIGKILL land mid-job.
"""

from __future__ import annotations

import os
import time

from service.jobs.queue import JobOutput
from service.jobs.runners import JobContext

WEIGHTS = {"road": 0.6, "car": 0.2}


def score(subset: list[str] | None) -> float:
    if subset is None:  # image features: the policy sees everything
        return 1.0
    return round(0.1 + sum(WEIGHTS.get(c, 0.0) for c in subset), 6)


def fake_swap_eval(ctx: JobContext) -> JobOutput:
    trial_s = float(os.environ.get("DA_TEST_TRIAL_S", "0"))
    for _ in range(ctx.job.config["trials"]):
        ctx.check_stop()
        time.sleep(trial_s)
    params = ctx.job.config.get("params", {})
    value = score(params.get("subset"))
    metrics = {
        "soft_success": value,
        "trials": ctx.job.config["trials"],
        "failures_by_maneuver": {"lane_stable": int(value < 0.5), "avoidance": 0, "recovery": 0},
    }
    return JobOutput(
        soft_success=value,
        metrics=metrics,
        params=params,
        provenance={"label": ctx.job.config.get("label"), "runner": "test", "worker": ctx.job.worker_id},
    )
