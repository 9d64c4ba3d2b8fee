"""Executors decide where workers run; the jobs table decides what runs.

- `inline`: one worker thread inside the API process (tests, notebooks).
- `local`: N worker processes on this machine, started with `spawn` (fork breaks CUDA and copies
  the parent's open database connections); each loads its model and policy once.
- `ray`: a driver loop that runs claimed jobs on long-lived Ray actors (`service.jobs.ray_executor`;
  the optional `ray` extra), with Ray's own retries off so the database decides.
- `none`: the API only queues; `dalab worker` processes, here or on other machines, do the work.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
from abc import ABC, abstractmethod
from multiprocessing.synchronize import Event as MpEvent

from da_engine.runtime import tune_allocator
from service.db.session import Database
from service.jobs.worker import Worker, make_worker_id
from service.observability import configure_logging
from service.settings import Settings

log = logging.getLogger("dalab.executor")


class Executor(ABC):
    name: str

    @abstractmethod
    def start(self) -> None: ...

    @abstractmethod
    def stop(self, timeout_s: float = 10.0) -> None: ...


class NoExecutor(Executor):
    name = "none"

    def start(self) -> None:
        log.info("executor 'none': jobs wait for external `dalab worker` processes")

    def stop(self, timeout_s: float = 10.0) -> None:
        return None


class InlineExecutor(Executor):
    name = "inline"

    def __init__(self, settings: Settings, db: Database) -> None:
        self.stop_event = threading.Event()
        self.worker = Worker(
            settings, db, worker_id=make_worker_id(0) + ":inline", stop_event=self.stop_event
        )
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(
            target=self.worker.run_forever, name="dalab-inline-worker", daemon=True
        )
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout_s)


def worker_process_main(settings: Settings, index: int, stop: MpEvent, parent_pid: int) -> None:
    """Entry point of one spawned worker process."""
    configure_logging(settings)
    tune_allocator()  # the process only runs jobs: keep freed activations for reuse (da_engine.runtime)
    db = Database(settings.resolved_database_url)
    worker = Worker(settings, db, worker_id=make_worker_id(index))
    # The multiprocessing event and an orphan check both end the loop: a parent killed with SIGKILL
    # cannot tell its children to stop, so they notice the new parent pid instead.
    worker.run_forever(should_exit=lambda: stop.is_set() or os.getppid() != parent_pid)
    db.dispose()


class LocalExecutor(Executor):
    name = "local"

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._ctx = mp.get_context("spawn")
        self._stop = self._ctx.Event()
        self._procs: list[mp.process.BaseProcess] = []

    def start(self) -> None:
        for index in range(self.settings.workers):
            proc = self._ctx.Process(
                target=worker_process_main,
                name=f"dalab-worker-{index}",
                args=(self.settings, index, self._stop, os.getpid()),
                daemon=False,
            )
            proc.start()
            self._procs.append(proc)
        log.info("started %d local worker processes", len(self._procs))

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        for proc in self._procs:
            proc.join(timeout_s)
            if proc.is_alive():  # stuck in a long trial: its lease expires and the job is re-run
                proc.terminate()
                proc.join(2)
        self._procs.clear()

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs if p.pid is not None]


def make_executor(settings: Settings, db: Database) -> Executor:
    if settings.executor == "inline":
        return InlineExecutor(settings, db)
    if settings.executor == "local":
        return LocalExecutor(settings)
    if settings.executor == "ray":
        from service.jobs.ray_executor import RayExecutor  # the optional extra: imported only when chosen

        return RayExecutor(settings, db)
    if settings.executor == "none":
        return NoExecutor()
    raise ValueError(f"executor: {settings.executor!r} is not one of 'inline', 'local', 'ray', 'none'")
