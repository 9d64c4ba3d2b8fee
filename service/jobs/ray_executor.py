"""`ray` executor: the jobs table decides what runs and how often; Ray decides where it runs.

A driver loop (a thread of `dalab serve --executor ray`, or `dalab worker --executor ray`) claims jobs
from the queue with the normal lease, one per free actor slot, and submits each to a long-lived Ray
actor whose `WorkerResources` keep models and policies loaded between jobs. While the task runs the
driver heartbeats the lease; the outcome is written through the same fenced queue calls a local
worker uses (`record_outcome`), so a stale attempt can never overwrite a newer one.

Ray's own recovery is off (`max_restarts=0`, `max_task_retries=0`): Ray never restarts an actor nor
retries its task. When an actor dies (node lost, OOM-killed, `ray.kill`) the driver stops heartbeating
that job; its lease expires, the reaper returns it to the queue (the attempt counts against
`max_attempts`) and it runs again on another actor, exactly like a local worker killed mid-job.
Cancelling a campaign (the heartbeat answers 'cancel') or losing the lease becomes `ray.cancel` of
the task, which the actor's job context sees at the next trial boundary.

Resources per job: the campaign's `resources` ({"cpus", "gpus"}), else DA_RAY_JOB_CPUS/DA_RAY_JOB_GPUS.
Actors are pooled by that shape; when every slot is taken by idle actors of other shapes, one of them
is retired to make room. A shape that no node of the cluster can hold fails the job at once instead of
waiting forever for a placement.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from sqlalchemy import select

from da_engine.runtime import tune_allocator
from service.db.models import Campaign
from service.db.session import Database
from service.jobs.executors import Executor
from service.jobs.queue import ClaimedJob, JobQueue
from service.jobs.runners import JobContext, WorkerResources, builtin_runners, load_plugins
from service.jobs.worker import JobOutcome, make_worker_id, record_outcome, run_job
from service.observability import JOB_ATTEMPTS, configure_logging, job_log_context
from service.settings import Settings

log = logging.getLogger("dalab.ray")

Shape = tuple[float, float]  # (cpus, gpus) one job reserves
_SHAPE_CACHE_MAX = 1024  # campaigns whose resources the driver remembers


def import_ray() -> ModuleType:
    try:
        import ray
    except ImportError as exc:
        raise ImportError(
            "executor 'ray' needs the ray extra: pip install 'drive-anywhere-lab[ray]' (or pip install ray)"
        ) from exc
    return ray


class RayJobContext(JobContext):
    """A job context that also stops when the driver `ray.cancel`s the task."""

    def should_stop(self) -> bool:
        if not self.stop_event.is_set() and import_ray().get_runtime_context().is_canceled():
            self.stop_event.set()
        return self.stop_event.is_set()


class JobActor:
    """One job slot on the cluster. Runs one job at a time; keeps models and policies between jobs."""

    def __init__(self, settings: Settings) -> None:
        configure_logging(settings)
        tune_allocator()  # an actor's process only runs jobs (da_engine.runtime)
        self.settings = settings
        self.db = Database(settings.resolved_database_url)
        self.resources = WorkerResources(settings, self.db)
        builtin_runners()
        load_plugins(settings.runner_plugins)

    def pid(self) -> int:
        return os.getpid()

    def run(self, job: ClaimedJob) -> JobOutcome:
        with job_log_context(job):
            ctx = RayJobContext(job=job, settings=self.settings, db=self.db, resources=self.resources)
            return run_job(ctx)


@dataclass
class _InFlight:
    job: ClaimedJob
    actor: Any  # ray.actor.ActorHandle
    shape: Shape
    ref: Any  # ray.ObjectRef of the JobOutcome
    next_beat: float
    cancel_sent: bool = False
    lease_lost: bool = False


class RayExecutor(Executor):
    name = "ray"

    def __init__(self, settings: Settings, db: Database) -> None:
        self.settings = settings
        self.queue = JobQueue(db, lease_s=settings.lease_s, retry_backoff_s=settings.retry_backoff_s)
        self.db = db
        self.worker_id = make_worker_id(0) + ":ray"
        self.max_actors = 0  # set by start(): job slots on the cluster
        self._ray: ModuleType | None = None
        self._actor_class: Any = None
        self._started_ray = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._idle: dict[Shape, list[Any]] = {}
        self._tasks: dict[Any, _InFlight] = {}
        self._shapes: dict[int, Shape] = {}
        self._lock = threading.Lock()  # guards _tasks for running() callers on other threads

    # --- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        ray = self._ray = import_ray()
        if not ray.is_initialized():
            # ray.init replaces the SIGTERM handler with one that exits at once; keep the host's
            # (uvicorn's, or `dalab worker`'s), so SIGTERM still means a graceful stop.
            host_handler = signal.getsignal(signal.SIGTERM)
            if self.settings.ray_address:
                ray.init(address=self.settings.ray_address)
            else:
                ray.init(
                    num_cpus=self.settings.ray_num_cpus or self.settings.workers, include_dashboard=False
                )
            if host_handler is not None and threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, host_handler)
            self._started_ray = True
        # Ray must never re-run anything by itself: the jobs table counts attempts and decides.
        self._actor_class = ray.remote(max_restarts=0, max_task_retries=0)(JobActor)
        self.max_actors = self._slots()
        self._thread = threading.Thread(target=self._loop, name="dalab-ray-driver", daemon=True)
        self._thread.start()
        log.info("ray executor: %d job slots on %s", self.max_actors, ray.cluster_resources())

    def _slots(self) -> int:
        """Jobs at once: DA_RAY_MAX_ACTORS, else the cluster's CPUs over the default CPUs per job."""
        if self.settings.ray_max_actors is not None:
            return self.settings.ray_max_actors
        assert self._ray is not None
        cpus = float(self._ray.cluster_resources().get("CPU", 0.0))
        return max(1, int(cpus // self.settings.ray_job_cpus))

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop claiming, give running jobs `timeout_s` to finish, then kill the actors.

        Jobs still running then keep their lease until it expires and run again elsewhere.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._ray is None:
            return
        deadline = time.monotonic() + timeout_s
        while self._tasks and time.monotonic() < deadline:
            self._collect(timeout_s=min(self.settings.poll_s, max(deadline - time.monotonic(), 0.0)))
            self._heartbeat_due()
        for task in list(self._tasks.values()):
            log.warning(
                "job %s still running at shutdown; its lease will expire and it runs again", task.job.id
            )
            self._ray.kill(task.actor, no_restart=True)
        with self._lock:
            self._tasks.clear()
        for actors in self._idle.values():
            for actor in actors:
                self._ray.kill(actor, no_restart=True)
        self._idle.clear()
        if self._started_ray:
            self._ray.shutdown()
            self._started_ray = False

    def running(self) -> dict[int, Any]:
        """Job id -> the Ray actor handle running it, for operators (and tests that kill one)."""
        with self._lock:
            return {task.job.id: task.actor for task in self._tasks.values()}

    # --- the driver loop ---------------------------------------------------------------------------
    def _loop(self) -> None:
        next_reap = 0.0
        while not self._stop.is_set():
            try:
                if time.monotonic() >= next_reap:
                    self.queue.reap()
                    self.max_actors = self._slots()  # nodes join and leave the cluster
                    next_reap = time.monotonic() + self.settings.reap_every_s
                self._fill_slots()
                self._collect(timeout_s=self.settings.poll_s)
                self._heartbeat_due()
            except Exception:  # the database went away for a moment: log, back off, go on
                log.exception("ray driver: queue error")
                self._stop.wait(self.settings.poll_s)

    def _fill_slots(self) -> None:
        while len(self._tasks) < self.max_actors and not self._stop.is_set():
            job = self.queue.claim(self.worker_id)
            if job is None:
                return
            self._submit(job)

    def _submit(self, job: ClaimedJob) -> None:
        assert self._ray is not None
        with job_log_context(job):
            shape = self._shape(job.campaign_id)
            actor = self._acquire(shape)
            if actor is None:
                problem = self._infeasible_message(shape)
                record_outcome(
                    self.queue, job, JobOutcome("failed", error=problem, retry=False), lease_lost=False
                )
                return
            ref = actor.run.remote(job)
            task = _InFlight(job, actor, shape, ref, next_beat=time.monotonic() + self.settings.heartbeat_s)
            with self._lock:
                self._tasks[ref] = task
            log.info("job %s attempt %s sent to a Ray actor (cpus=%g, gpus=%g)", job.id, job.attempt, *shape)

    def _collect(self, timeout_s: float) -> None:
        assert self._ray is not None
        if not self._tasks:
            self._stop.wait(timeout_s)
            return
        refs = list(self._tasks)
        ready, _ = self._ray.wait(refs, num_returns=1, timeout=timeout_s)
        if ready:
            ready, _ = self._ray.wait(refs, num_returns=len(refs), timeout=0)
        for ref in ready:
            with self._lock:
                task = self._tasks.pop(ref)
            self._finish(task)

    def _finish(self, task: _InFlight) -> None:
        ray = self._ray
        assert ray is not None
        job = task.job
        with job_log_context(job):
            try:
                outcome = ray.get(task.ref)
            except ray.exceptions.TaskCancelledError:
                outcome = JobOutcome("cancelled")
            except ray.exceptions.RayTaskError as exc:  # raised outside the runner: the actor is fine
                outcome = JobOutcome("failed", error=f"ray task error: {exc}", retry=True)
            except ray.exceptions.RayError as exc:  # actor died, node lost, object lost
                log.warning(
                    "job %s attempt %s lost its Ray actor (%s); the lease expires and the job runs again",
                    job.id,
                    job.attempt,
                    type(exc).__name__,
                )
                ray.kill(task.actor, no_restart=True)  # in case it is only unreachable, not dead
                JOB_ATTEMPTS.labels(job.kind, "lost").inc()
                return
            self._idle.setdefault(task.shape, []).append(task.actor)
            record_outcome(self.queue, job, outcome, lease_lost=task.lease_lost)

    def _heartbeat_due(self) -> None:
        assert self._ray is not None
        now = time.monotonic()
        for task in list(self._tasks.values()):
            if task.lease_lost or now < task.next_beat:
                continue
            task.next_beat = now + self.settings.heartbeat_s
            try:
                state = self.queue.heartbeat(task.job)
            except Exception:
                log.exception("heartbeat for job %s failed; retrying", task.job.id)
                continue
            if state == "lost":
                task.lease_lost = True
                self._ray.cancel(task.ref)
            elif state == "cancel" and not task.cancel_sent:
                task.cancel_sent = True
                self._ray.cancel(task.ref)
                log.info("job %s: campaign cancelled; Ray task cancelled", task.job.id)

    # --- actors and resources ----------------------------------------------------------------------
    def _shape(self, campaign_id: int) -> Shape:
        if campaign_id not in self._shapes:
            with self.db.read_session() as session:
                request = session.scalar(select(Campaign.request).where(Campaign.id == campaign_id)) or {}
            wanted = request.get("resources") or {}
            cpus, gpus = wanted.get("cpus"), wanted.get("gpus")
            if len(self._shapes) >= _SHAPE_CACHE_MAX:
                self._shapes.clear()
            self._shapes[campaign_id] = (
                float(self.settings.ray_job_cpus if cpus is None else cpus),
                float(self.settings.ray_job_gpus if gpus is None else gpus),
            )
        return self._shapes[campaign_id]

    def _acquire(self, shape: Shape) -> Any | None:
        """An idle actor of this shape, else a new one (retiring an idle actor of another shape when
        every slot is taken); None when no node of the cluster could ever place it."""
        assert self._ray is not None
        if idle := self._idle.get(shape):
            return idle.pop()
        if not self._feasible(shape):
            return None
        if len(self._tasks) + sum(len(actors) for actors in self._idle.values()) >= self.max_actors:
            other = next(s for s, actors in self._idle.items() if actors)
            self._ray.kill(self._idle[other].pop(), no_restart=True)
        cpus, gpus = shape
        return self._actor_class.options(num_cpus=cpus, num_gpus=gpus).remote(self.settings)

    def _node_capacity(self) -> list[tuple[float, float]]:
        assert self._ray is not None
        return [
            (float(node["Resources"].get("CPU", 0.0)), float(node["Resources"].get("GPU", 0.0)))
            for node in self._ray.nodes()
            if node.get("Alive")
        ]

    def _feasible(self, shape: Shape) -> bool:
        return any(cpus >= shape[0] and gpus >= shape[1] for cpus, gpus in self._node_capacity())

    def _infeasible_message(self, shape: Shape) -> str:
        nodes = ", ".join(f"cpus={c:g} gpus={g:g}" for c, g in self._node_capacity()) or "none alive"
        return (
            f"resources: the campaign asks for cpus={shape[0]:g}, gpus={shape[1]:g} per job, more than any "
            f"Ray node has ({nodes}); lower `resources` or add a node that large"
        )
