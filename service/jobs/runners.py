"""Job kind -> the function that runs it, and the per-process resources those functions share.

A runner takes a `JobContext` and returns a `JobOutput`. It calls `ctx.check_stop()` at every trial
boundary (the engine's `should_stop` hook), which raises `JobCancelled` once the job was cancelled or
its lease was lost. `PermanentJobError` fails the job without retrying (bad config, LLM gave up);
any other exception is retried with backoff until the job runs out of attempts.

Plugins (and tests of the queue itself) add kinds with `@register_runner("kind")`, listed in
`DA_RUNNER_PLUGINS` so every worker process imports them.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from service.jobs.queue import ClaimedJob, JobOutput

if TYPE_CHECKING:
    from service.db.session import Database
    from service.settings import Settings


class JobCancelled(Exception):
    """Raised at a trial boundary when the job should stop."""


class PermanentJobError(RuntimeError):
    """A failure that retrying cannot fix."""


Runner = Callable[["JobContext"], JobOutput]
RUNNERS: dict[str, Runner] = {}


def register_runner(kind: str, *, replace: bool = False) -> Callable[[Runner], Runner]:
    def decorate(fn: Runner) -> Runner:
        if kind in RUNNERS and not replace and RUNNERS[kind] is not fn:
            raise ValueError(f"runner kind {kind!r} is already registered; pass replace=True to override")
        RUNNERS[kind] = fn
        return fn

    return decorate


def get_runner(kind: str) -> Runner:
    try:
        return RUNNERS[kind]
    except KeyError:
        raise PermanentJobError(
            f"no runner for job kind {kind!r}; known kinds: {sorted(RUNNERS)} "
            "(plugins are imported from DA_RUNNER_PLUGINS)"
        ) from None


def load_plugins(modules: list[str]) -> None:
    for name in modules:
        importlib.import_module(name)


@dataclass
class WorkerResources:
    """Heavy objects loaded once per worker process and reused by every job it runs."""

    settings: Settings
    db: Database
    _cache: dict[tuple[str, str], Any] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def get(self, kind: str, name: str, load: Callable[[], Any]) -> Any:
        with self._lock:
            if (kind, name) not in self._cache:
                self._cache[(kind, name)] = load()
            return self._cache[(kind, name)]

    def model(self, model_id: str) -> Any:
        from service import engine

        return self.get("model", model_id, lambda: engine.load_model(model_id, self.db))

    def policy(self, name: str) -> Any:
        from service import engine

        return self.get("policy", name, lambda: engine.load_policy(name, self.db))

    def llm(self) -> Any:
        from service.llm_cache import build_llm

        return self.get("llm", "default", lambda: build_llm(self.settings, self.db))


@dataclass
class JobContext:
    job: ClaimedJob
    settings: Settings
    db: Database
    resources: WorkerResources
    stop_event: threading.Event = field(default_factory=threading.Event)

    def should_stop(self) -> bool:
        return self.stop_event.is_set()

    def check_stop(self) -> None:
        if self.should_stop():  # through should_stop, so executors can add their own stop signal
            raise JobCancelled(f"job {self.job.id} stopped at a trial boundary")

    @property
    def artifacts_dir(self) -> Path:
        path = self.settings.artifacts_dir / f"campaign-{self.job.campaign_id}"
        path.mkdir(parents=True, exist_ok=True)
        return path


def builtin_runners() -> None:
    """Register the product's job kinds (imported lazily: the engine is heavy).

    A kind a plugin registered first keeps the plugin's runner, so plugins can override built-ins.
    """
    from service import engine, orchestrator

    builtins: dict[str, Runner] = {
        "plan": orchestrator.run_plan,
        "summarize": orchestrator.run_summary,
        "swap_eval": engine.run_swap_evaluation,
        "train": engine.run_training,
        "probe": engine.run_probe,
    }
    for kind, fn in builtins.items():
        RUNNERS.setdefault(kind, fn)
