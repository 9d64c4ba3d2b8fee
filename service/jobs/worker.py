"""The worker loop: claim a job, run it under a heartbeat, record the outcome; reap expired leases."""

from __future__ import annotations

import contextvars
import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from service.db.session import Database
from service.jobs.queue import ClaimedJob, JobOutput, JobQueue, StaleAttemptError
from service.jobs.runners import (
    JobCancelled,
    JobContext,
    PermanentJobError,
    WorkerResources,
    builtin_runners,
    get_runner,
    load_plugins,
)
from service.observability import JOB_ATTEMPTS, job_log_context
from service.settings import Settings

log = logging.getLogger("dalab.worker")


def make_worker_id(index: int = 0) -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{index}"


@dataclass(frozen=True)
class JobOutcome:
    """How one attempt ended, before it is written: what `run_job` hands to `record_outcome`."""

    status: Literal["succeeded", "cancelled", "failed"]
    output: JobOutput | None = None
    error: str | None = None
    retry: bool = True  # for failures: False when retrying cannot help


def run_job(ctx: JobContext) -> JobOutcome:
    """Run the job's runner and classify how it ended (shared by local workers and Ray actors)."""
    job = ctx.job
    try:
        output = get_runner(job.kind)(ctx)
    except JobCancelled:
        return JobOutcome("cancelled")
    except (PermanentJobError, ImportError) as exc:  # retrying cannot install missing code
        permanent = str(exc) if isinstance(exc, PermanentJobError) else f"{type(exc).__name__}: {exc}"
        return JobOutcome("failed", error=permanent, retry=False)
    except Exception as exc:
        log.warning("job %s attempt %s failed:\n%s", job.id, job.attempt, traceback.format_exc())
        return JobOutcome("failed", error=f"{type(exc).__name__}: {exc}", retry=True)
    return JobOutcome("succeeded", output=output)


def record_outcome(queue: JobQueue, job: ClaimedJob, outcome: JobOutcome, *, lease_lost: bool) -> str:
    """Write the attempt's end through the fenced queue calls; returns the metric outcome label.

    A success that arrives after the lease was lost is dropped: the job went back to the queue and a
    newer attempt owns it. A write refused as stale (reaped or re-claimed meanwhile) is logged, not raised.
    """
    label: str = outcome.status
    try:
        if outcome.status == "succeeded" and lease_lost:
            log.warning(
                "job %s attempt %s finished after losing its lease; result dropped", job.id, job.attempt
            )
            label = "lost"
        elif outcome.status == "succeeded":
            assert outcome.output is not None
            queue.complete(job, outcome.output)
        elif outcome.status == "cancelled":
            queue.mark_cancelled(job)
        else:
            assert outcome.error is not None
            label = "retry" if queue.fail(job, outcome.error, retry=outcome.retry) == "queued" else "failed"
    except StaleAttemptError as exc:
        log.warning("job %s: %s; a newer attempt owns it", job.id, exc)
        label = "lost"
    JOB_ATTEMPTS.labels(job.kind, label).inc()
    return label


class Worker:
    def __init__(
        self,
        settings: Settings,
        db: Database,
        *,
        worker_id: str | None = None,
        stop_event: threading.Event | None = None,
    ) -> None:
        self.settings = settings
        self.db = db
        self.worker_id = worker_id or make_worker_id()
        self.queue = JobQueue(db, lease_s=settings.lease_s, retry_backoff_s=settings.retry_backoff_s)
        self.resources = WorkerResources(settings, db)
        self.stop_event = stop_event or threading.Event()
        self._next_reap = 0.0
        builtin_runners()
        load_plugins(settings.runner_plugins)

    def run_forever(self, should_exit: Callable[[], bool] | None = None) -> None:
        log.info("worker %s polling %s", self.worker_id, self.db.url.render_as_string(hide_password=True))
        while not self.stop_event.is_set() and not (should_exit and should_exit()):
            try:
                worked = self.run_once()
            except Exception:  # the database went away for a moment: log, back off, go on
                log.exception("worker %s: queue error", self.worker_id)
                worked = False
            if not worked:
                self.stop_event.wait(self.settings.poll_s)

    def run_once(self) -> bool:
        """Reap if due, then claim and run at most one job. False when the queue had nothing."""
        if time.monotonic() >= self._next_reap:
            self.queue.reap()
            self._next_reap = time.monotonic() + self.settings.reap_every_s
        job = self.queue.claim(self.worker_id)
        if job is None:
            return False
        self.execute(job)
        return True

    def drain(self, max_jobs: int = 10_000) -> int:
        """Run jobs until none is claimable (tests and the inline executor)."""
        done = 0
        while done < max_jobs and self.run_once():
            done += 1
        return done

    def execute(self, job: ClaimedJob) -> None:
        with job_log_context(job):
            ctx = JobContext(job=job, settings=self.settings, db=self.db, resources=self.resources)
            lost = threading.Event()
            beat_stop = threading.Event()
            beat = threading.Thread(  # in a copy of this context, so its log records carry the job's ids
                target=contextvars.copy_context().run,
                args=(self._heartbeat, job, ctx, lost, beat_stop),
                daemon=True,
                name=f"heartbeat-{job.id}",
            )
            beat.start()
            try:
                outcome = run_job(ctx)
            finally:
                beat_stop.set()
                beat.join()
            record_outcome(self.queue, job, outcome, lease_lost=lost.is_set())

    def _heartbeat(
        self, job: ClaimedJob, ctx: JobContext, lost: threading.Event, done: threading.Event
    ) -> None:
        while not done.wait(self.settings.heartbeat_s):
            try:
                state = self.queue.heartbeat(job)
            except Exception:
                log.exception("heartbeat for job %s failed; retrying", job.id)
                continue
            if state == "lost":
                lost.set()
                ctx.stop_event.set()
                return
            if state == "cancel":
                ctx.stop_event.set()
