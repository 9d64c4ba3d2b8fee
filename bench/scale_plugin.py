"""Runner plugin for `bench.scale` (DA_RUNNER_PLUGINS=bench.scale_plugin): a CPU-bound stand-in for the
closed-loop evaluation, so executor throughput is measured on fixed, known work per job.

Each trial burns DA_BENCH_TRIAL_CPU_S seconds of this thread's CPU time (not wall time: a job slowed by
a busy neighbour still does the same work), then passes a trial boundary like the real evaluation.
"""

from __future__ import annotations

import os
import time

from service.jobs.queue import JobOutput
from service.jobs.runners import JobContext, register_runner

TRIAL_CPU_ENV = "DA_BENCH_TRIAL_CPU_S"


def burn_cpu(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        sum(i * i for i in range(1000))


@register_runner("swap_eval", replace=True)
def cpu_bound_swap_eval(ctx: JobContext) -> JobOutput:
    trial_s = float(os.environ.get(TRIAL_CPU_ENV, "0.05"))
    for _ in range(ctx.job.config["trials"]):
        ctx.check_stop()
        burn_cpu(trial_s)
    params = ctx.job.config.get("params", {})
    subset = params.get("subset")
    score = 1.0 if subset is None else round(len(subset) / 8, 6)
    return JobOutput(
        soft_success=score,
        metrics={"soft_success": score, "trials": ctx.job.config["trials"]},
        params=params,
        provenance={"label": ctx.job.config.get("label"), "runner": "bench.scale_plugin", "pid": os.getpid()},
    )
