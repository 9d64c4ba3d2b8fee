"""The worker loop: claim a job, run it under a heartbeat, record the outcome; reap expired leases."""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable

from service.db.session import Database
from service.jobs.queue import ClaimedJob, JobQueue, StaleAttemptError
from service.jobs.runners import (
    JobCancelled,
    JobContext,
    PermanentJobError,
    WorkerResources,
    builtin_runners,
    get_runner,
    load_plugins,
)
from service.settings import Settings

log = logging.getLogger("dalab.worker")


def make_worker_id(index: int = 0) -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{index}"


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
        ctx = JobContext(job=job, settings=self.settings, db=self.db, resources=self.resources)
        lost = threading.Event()
        beat_stop = threading.Event()
        beat = threading.Thread(
            target=self._heartbeat, args=(job, ctx, lost, beat_stop), daemon=True, name=f"heartbeat-{job.id}"
        )
        beat.start()
        try:
            output = get_runner(job.kind)(ctx)
        except JobCancelled:
            self._record(job, lambda: self.queue.mark_cancelled(job))
        except (PermanentJobError, ImportError) as exc:  # retrying cannot install missing code
            permanent = str(exc) if isinstance(exc, PermanentJobError) else f"{type(exc).__name__}: {exc}"
            self._record(job, lambda: self.queue.fail(job, permanent, retry=False))
        except Exception as exc:
            log.warning("job %s attempt %s failed:\n%s", job.id, job.attempt, traceback.format_exc())
            transient = f"{type(exc).__name__}: {exc}"
            self._record(job, lambda: self.queue.fail(job, transient, retry=True))
        else:
            if lost.is_set():
                log.warning(
                    "job %s attempt %s finished after losing its lease; result dropped", job.id, job.attempt
                )
            else:
                self._record(job, lambda: self.queue.complete(job, output))
        finally:
            beat_stop.set()
            beat.join()

    def _record(self, job: ClaimedJob, write: Callable[[], object]) -> None:
        try:
            write()
        except StaleAttemptError as exc:
            log.warning("job %s: %s; a newer attempt owns it", job.id, exc)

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
