"""Runner plugin for the scale tests: the service suite's fake evaluation, plus the pid that ran it
(so a test can tell a Ray actor's process from the test process)."""

from __future__ import annotations

import os

from dalab_fake_runner import fake_swap_eval

from service.jobs.queue import JobOutput
from service.jobs.runners import JobContext, register_runner


@register_runner("swap_eval", replace=True)
def swap_eval_with_pid(ctx: JobContext) -> JobOutput:
    output = fake_swap_eval(ctx)
    output.provenance["pid"] = os.getpid()
    return output
