"""Metrics (Prometheus) and structured logs (one JSON object per line) for the API, workers and actors.

Two kinds of metrics:

- Process metrics, counted where the event happens: HTTP request latency (API), LLM cache lookups and
  upstream LLM requests (whichever process plans), job attempts by outcome (workers, Ray driver).
  `dalab serve` points `PROMETHEUS_MULTIPROC_DIR` at a fresh folder before anything imports
  `prometheus_client` (see `service.cli`), so its local worker processes and local Ray actors write
  there and `/metrics` adds them up (prometheus_client's multiprocess mode).
- Cluster metrics, read from the database at scrape time (`DatabaseCollector`): jobs by state, queue
  depth, expired leases, campaigns by state, and the job-duration histogram. The jobs table is the
  source of truth, so these are right however many machines run workers.

Logs: `configure_logging(settings)` installs a `JsonFormatter` when `DA_LOG_FORMAT=json`; every record
made inside `job_log_context(job)` carries `campaign_id`, `job_id`, `attempt` and `kind`.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime as dt
import json
import logging
import os
import time
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import REGISTRY, CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.multiprocess import MultiProcessCollector
from sqlalchemy import Float, and_, case, cast, func, select

from service.db.models import Campaign, Job, utcnow

if TYPE_CHECKING:
    from starlette.types import ASGIApp, Message, Receive, Scope, Send

    from service.db.session import Database
    from service.jobs.queue import ClaimedJob
    from service.settings import Settings

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
# Seconds; jobs range from a plan step (sub-second) to a long closed-loop evaluation (tens of minutes).
JOB_BUCKETS = (0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)

# --- process metrics -------------------------------------------------------------------------------

HTTP_REQUEST_SECONDS = Histogram(
    "dalab_http_request_duration_seconds",
    "HTTP request latency by route template (unmatched paths share one label)",
    ["method", "route", "status"],
)
LLM_CACHE_LOOKUPS = Counter(
    "dalab_llm_cache_lookups_total", "LLM response-cache lookups by result (hit or miss)", ["result"]
)
LLM_REQUESTS = Counter(
    "dalab_llm_requests_total",
    "Answers fetched from the LLM (cache misses that were stored)",
    ["task", "model"],
)
LLM_REQUEST_SECONDS = Histogram(
    "dalab_llm_request_duration_seconds",
    "Latency of LLM answers fetched upstream, retries included",
    ["task"],
    buckets=(0.01, 0.1, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0),
)
JOB_ATTEMPTS = Counter(
    "dalab_job_attempts_total",
    "Job attempts by how they ended: succeeded, retry, failed, cancelled, lost (lease or worker gone)",
    ["kind", "outcome"],
)


# --- cluster metrics from the database -------------------------------------------------------------


class DatabaseCollector:
    """Gauges and a histogram computed from the jobs and campaigns tables at every scrape."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def describe(self) -> Iterable[Metric]:
        return []  # nothing to check for duplicates: the names are ours alone

    def collect(self) -> Iterator[Metric]:
        now = utcnow()
        with self.db.read_session() as session:
            jobs = session.execute(select(Job.kind, Job.status, func.count()).group_by(Job.kind, Job.status))
            by_state = GaugeMetricFamily("dalab_jobs", "Jobs by kind and state", labels=["kind", "state"])
            for kind, status, count in jobs:
                by_state.add_metric([kind, status], count)
            ready = and_(Job.available_at <= now, Job.stage <= Campaign.stage)
            depth = session.execute(
                select(
                    func.coalesce(func.sum(case((ready, 1), else_=0)), 0),
                    func.count(),
                )
                .select_from(Job)
                .join(Campaign, Campaign.id == Job.campaign_id)
                .where(Job.status == "queued")
            ).one()
            expired = session.scalar(
                select(func.count()).where(Job.status == "running", Job.lease_expires_at < now)
            )
            campaigns = session.execute(select(Campaign.status, func.count()).group_by(Campaign.status))
            campaign_family = GaugeMetricFamily("dalab_campaigns", "Campaigns by state", labels=["state"])
            for status, count in campaigns:
                campaign_family.add_metric([status], count)
            durations = self._durations(session)
        queue = GaugeMetricFamily(
            "dalab_queue_depth",
            "Queued jobs: ready = claimable now; delayed = waiting for a retry backoff or an earlier stage",
            labels=["state"],
        )
        queue.add_metric(["ready"], int(depth[0]))
        queue.add_metric(["delayed"], int(depth[1]) - int(depth[0]))
        lease = GaugeMetricFamily(
            "dalab_jobs_lease_expired", "Running jobs whose lease expired and the reaper has not yet returned"
        )
        lease.add_metric([], expired or 0)
        yield from (by_state, queue, lease, campaign_family, durations)

    def _durations(self, session: Any) -> HistogramMetricFamily:
        """Run time of the last attempt of every finished job, bucketed in SQL (one pass, no rows)."""
        if self.db.dialect == "postgresql":
            seconds = func.extract("epoch", Job.finished_at - Job.started_at)
        else:  # SQLite stores ISO text; julianday() turns it into fractional days
            seconds = (func.julianday(Job.finished_at) - func.julianday(Job.started_at)) * 86400.0
        seconds = cast(seconds, Float)
        columns = [func.sum(case((seconds <= bound, 1), else_=0)) for bound in JOB_BUCKETS]
        rows = session.execute(
            select(Job.kind, Job.status, func.count(), func.coalesce(func.sum(seconds), 0.0), *columns)
            .where(Job.finished_at.is_not(None), Job.started_at.is_not(None))
            .group_by(Job.kind, Job.status)
        ).all()
        family = HistogramMetricFamily(
            "dalab_job_duration_seconds",
            "Run time of the last attempt of finished jobs",
            labels=["kind", "state"],
        )
        for kind, status, count, total, *cumulative in rows:
            buckets = [(repr(b), int(n or 0)) for b, n in zip(JOB_BUCKETS, cumulative, strict=True)]
            family.add_metric([kind, status], [*buckets, ("+Inf", int(count))], float(total))
        return family


class _ProcessRegistry:
    """Delegates to the default registry, so one scrape registry can hold it and a per-app collector."""

    def describe(self) -> Iterable[Metric]:
        return []

    def collect(self) -> Iterable[Metric]:
        return REGISTRY.collect()


def render_metrics(db: Database) -> bytes:
    """The Prometheus text exposition: process metrics (every local process when multiprocess) + DB."""
    registry = CollectorRegistry()
    if os.environ.get(MULTIPROC_ENV):
        MultiProcessCollector(registry)
    else:
        registry.register(_ProcessRegistry())  # type: ignore[arg-type]
    registry.register(DatabaseCollector(db))  # type: ignore[arg-type]
    return generate_latest(registry)


class HttpMetricsMiddleware:
    """Times every HTTP request; labels by the matched route template to keep cardinality bounded."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = [500]

        async def record_status(message: Message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        start = time.perf_counter()
        try:
            await self.app(scope, receive, record_status)
        finally:
            route = getattr(scope.get("route"), "path", None) or "unmatched"
            HTTP_REQUEST_SECONDS.labels(scope["method"], route, str(status[0])).observe(
                time.perf_counter() - start
            )


# --- structured logs -------------------------------------------------------------------------------

_LOG_FIELDS: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar(
    "dalab_log_fields", default=None
)
# Attributes every LogRecord has; anything else on a record came from `extra=` and is logged as a field.
_RECORD_ATTRS = frozenset(vars(logging.LogRecord("x", 0, "", 0, "", None, None))) | {"message", "asctime"}


@contextlib.contextmanager
def log_fields(**fields: Any) -> Iterator[None]:
    """Add fields (campaign_id, job_id, ...) to every log record made in this context."""
    token = _LOG_FIELDS.set({**(_LOG_FIELDS.get() or {}), **fields})
    try:
        yield
    finally:
        _LOG_FIELDS.reset(token)


def job_log_context(job: ClaimedJob) -> contextlib.AbstractContextManager[None]:
    return log_fields(campaign_id=job.campaign_id, job_id=job.id, attempt=job.attempt, kind=job.kind)


class ContextFieldsFilter(logging.Filter):
    """Stamps the `log_fields` of the emitting context onto each record (in the emitting thread, so
    a formatter that runs later, or elsewhere, still sees the right ids)."""

    def filter(self, record: logging.LogRecord) -> bool:
        for key, value in (_LOG_FIELDS.get() or {}).items():
            record.__dict__.setdefault(key, value)
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, message, then every field stamped by
    `ContextFieldsFilter` or passed with `extra=`, and the traceback as `exc`."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": dt.datetime.fromtimestamp(record.created, dt.UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
            "pid": record.process,
        }
        # Underscored attributes are other libraries' bookkeeping (Ray stamps `_ray_timestamp_ns`).
        entry.update({k: v for k, v in vars(record).items() if k not in _RECORD_ATTRS and k[0] != "_"})
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def configure_logging(settings: Settings) -> None:
    """Root logging for a dalab process: text for people, JSON for log shippers (DA_LOG_FORMAT)."""
    handler = logging.StreamHandler()
    handler.addFilter(ContextFieldsFilter())
    if settings.log_format == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(settings.log_level.upper())
