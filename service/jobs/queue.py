"""The job queue: the `jobs` table is the source of truth.

A claim is one atomic statement: `UPDATE ... WHERE id = (SELECT ... FOR UPDATE SKIP LOCKED) RETURNING`
on PostgreSQL, and the same `UPDATE ... RETURNING` on SQLite, where the write lock makes it atomic.
Every claim increments `attempt`; heartbeat, complete and fail all match on (id, attempt, running), so
a worker whose lease expired and whose job was claimed again (a newer attempt) cannot overwrite it.
Results are inserted by job key with ON CONFLICT DO NOTHING, so a result is written at most once.

Campaign stages: a job is claimable once `job.stage <= campaign.stage`. Every job that finishes (in the
same transaction, with the campaign row locked so two finishers cannot both miss the last one)
advances the campaign to the lowest stage that still has unfinished jobs, or closes the campaign.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from sqlalchemy import Row, func, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from service.db.models import Artifact, Campaign, Job, Result, utcnow
from service.db.session import Database

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
UNFINISHED = ("queued", "running")
# Jobs whose failure makes the whole campaign fail (an evaluation job failing is a result to report).
CONTROL_KINDS = ("plan", "summarize")


class StaleAttemptError(RuntimeError):
    """The job was re-claimed (newer attempt), cancelled or reaped: this worker's write is refused."""


class CampaignStateError(ValueError):
    """The campaign is not in a state that allows the requested transition."""


@dataclass(frozen=True)
class ClaimedJob:
    id: int
    campaign_id: int
    key: str
    kind: str
    stage: int
    config: dict[str, Any]
    attempt: int
    max_attempts: int
    worker_id: str


@dataclass(frozen=True)
class ArtifactFile:
    """A file a runner wrote; its fields are the `artifacts` row's columns beside the owning job."""

    kind: str
    name: str
    media_type: str
    path: str  # relative to settings.artifacts_dir
    size_bytes: int


@dataclass
class JobOutput:
    """What a runner hands back; becomes one `results` row (and its artifacts) when `record` is set."""

    metrics: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    soft_success: float | None = None
    artifacts: list[ArtifactFile] = field(default_factory=list)
    record: bool = True  # control jobs (plan, summarize) store their output elsewhere


@dataclass(frozen=True)
class CancelReport:
    cancelled: int  # queued jobs cancelled at once
    stopping: int  # running jobs asked to stop at their next trial boundary
    status: str


class JobQueue:
    def __init__(self, db: Database, *, lease_s: float, retry_backoff_s: float) -> None:
        self.db = db
        self.lease_s = lease_s
        self.retry_backoff_s = retry_backoff_s

    # --- worker side -------------------------------------------------------------------------
    def claim(self, worker_id: str, kinds: Sequence[str] | None = None) -> ClaimedJob | None:
        now = utcnow()
        pick = (
            select(Job.id)
            .join(Campaign, Campaign.id == Job.campaign_id)
            .where(Job.status == "queued", Job.available_at <= now, Job.stage <= Campaign.stage)
            .order_by(Job.priority.desc(), Job.id)
            .limit(1)
            .with_for_update(skip_locked=True, of=Job)
        )
        if kinds is not None:
            pick = pick.where(Job.kind.in_(list(kinds)))
        stmt = (
            update(Job)
            .where(Job.id == pick.scalar_subquery())
            .values(
                status="running",
                attempt=Job.attempt + 1,
                lease_owner=worker_id,
                lease_expires_at=now + dt.timedelta(seconds=self.lease_s),
                heartbeat_at=now,
                started_at=now,
            )
            .returning(
                Job.id,
                Job.campaign_id,
                Job.key,
                Job.kind,
                Job.stage,
                Job.config,
                Job.attempt,
                Job.max_attempts,
            )
            .execution_options(synchronize_session=False)
        )
        with self.db.session() as session:
            row = session.execute(stmt).first()
            session.commit()
        if row is None:
            return None
        return ClaimedJob(*row, worker_id=worker_id)

    def heartbeat(self, job: ClaimedJob) -> Literal["ok", "cancel", "lost"]:
        """Extend the lease; 'cancel' asks the runner to stop at its next trial boundary."""
        now = utcnow()
        with self.db.session() as session:
            row = _update_job(
                session,
                _fence(job),
                returning=Job.cancel_requested,
                heartbeat_at=now,
                lease_expires_at=now + dt.timedelta(seconds=self.lease_s),
            )
            session.commit()
        if row is None:
            return "lost"
        return "cancel" if row[0] else "ok"

    def complete(self, job: ClaimedJob, output: JobOutput) -> None:
        now = utcnow()
        with self.db.session() as session:
            _lock_campaign(session, job.campaign_id)
            self._finish(session, job, status="succeeded", error=None, now=now)
            if output.record:
                self._insert_result(session, job, output)
            session.add_all(
                Artifact(campaign_id=job.campaign_id, job_id=job.id, **asdict(art))
                for art in output.artifacts
            )
            self._advance(session, job.campaign_id, now)
            session.commit()

    def fail(self, job: ClaimedJob, error: str, *, retry: bool = True) -> JobStatus:
        """Record a failure: back to the queue with exponential backoff while attempts remain."""
        now = utcnow()
        with self.db.session() as session:
            _lock_campaign(session, job.campaign_id)
            if retry and job.attempt < job.max_attempts:
                self._release(
                    session, job, status="queued", error=error, available_at=self._retry_at(job.attempt, now)
                )
                session.commit()
                return "queued"
            self._finish(session, job, status="failed", error=error, now=now)
            self._advance(session, job.campaign_id, now)
            session.commit()
            return "failed"

    def mark_cancelled(self, job: ClaimedJob, note: str = "cancelled at a trial boundary") -> None:
        now = utcnow()
        with self.db.session() as session:
            _lock_campaign(session, job.campaign_id)
            self._finish(session, job, status="cancelled", error=note, now=now)
            self._advance(session, job.campaign_id, now)
            session.commit()

    def reap(self) -> int:
        """Return jobs with expired leases to the queue (or fail them when out of attempts)."""
        now = utcnow()
        with self.db.read_session() as session:
            expired = session.execute(
                select(
                    Job.id,
                    Job.campaign_id,
                    Job.attempt,
                    Job.max_attempts,
                    Job.lease_owner,
                    Job.cancel_requested,
                ).where(Job.status == "running", Job.lease_expires_at < now)
            ).all()
        reaped = 0
        for job_id, campaign_id, attempt, max_attempts, owner, cancel_requested in expired:
            # Campaign row first, then the fenced job update: the same lock order as complete/fail.
            with self.db.session() as session:
                _lock_campaign(session, campaign_id)
                error = f"lease expired on attempt {attempt} (worker {owner} stopped heartbeating)"
                fence = (
                    Job.id == job_id,
                    Job.attempt == attempt,
                    Job.status == "running",
                    Job.lease_expires_at < now,
                )
                finished = cancel_requested or attempt >= max_attempts
                if finished:
                    values: dict[str, Any] = dict(
                        status="cancelled" if cancel_requested else "failed", finished_at=now
                    )
                else:
                    values = dict(status="queued", available_at=self._retry_at(attempt, now))
                row = _update_job(
                    session, fence, error=error, lease_owner=None, lease_expires_at=None, **values
                )
                if row is not None:
                    reaped += 1
                    if finished:
                        self._advance(session, campaign_id, now)
                session.commit()
        return reaped

    # --- campaign side -----------------------------------------------------------------------
    def cancel_campaign(self, campaign_id: int) -> CancelReport:
        now = utcnow()
        with self.db.session() as session:
            campaign = _lock_campaign(session, campaign_id)
            if campaign.status in ("succeeded", "failed", "cancelled"):
                return CancelReport(0, 0, campaign.status)
            cancelled = session.execute(
                update(Job)
                .where(Job.campaign_id == campaign_id, Job.status == "queued")
                .values(status="cancelled", error="cancelled before it ran", finished_at=now)
                .execution_options(synchronize_session=False)
            ).rowcount
            stopping = session.execute(
                update(Job)
                .where(Job.campaign_id == campaign_id, Job.status == "running")
                .values(cancel_requested=True)
                .execution_options(synchronize_session=False)
            ).rowcount
            campaign.status = "cancelling"
            self._advance(session, campaign_id, now)
            session.commit()
            return CancelReport(cancelled, stopping, campaign.status)

    def cancel_job(self, job_id: int) -> str:
        now = utcnow()
        with self.db.session() as session:
            job = session.get(Job, job_id)
            if job is None:
                raise LookupError(f"job {job_id} does not exist")
            _lock_campaign(session, job.campaign_id)
            session.refresh(job)
            if job.status == "queued":
                job.status, job.error, job.finished_at = "cancelled", "cancelled before it ran", now
                session.flush()
                self._advance(session, job.campaign_id, now)
            elif job.status == "running":
                job.cancel_requested = True
            session.commit()
            return job.status

    def resume_campaign(self, campaign_id: int, *, retry_failed: bool, max_attempts: int) -> int:
        """Re-queue cancelled (and optionally failed) jobs; returns how many were re-queued."""
        now = utcnow()
        statuses = ["cancelled", "failed"] if retry_failed else ["cancelled"]
        with self.db.session() as session:
            campaign = _lock_campaign(session, campaign_id)
            if campaign.status in ("queued", "planning", "running", "cancelling"):
                raise CampaignStateError(
                    f"campaign {campaign_id} is {campaign.status}; only a finished campaign can be resumed"
                )
            # A resumed job gets a fresh attempt budget on top of the claims it already used.
            requeued = session.execute(
                update(Job)
                .where(Job.campaign_id == campaign_id, Job.status.in_(statuses))
                .values(
                    status="queued",
                    cancel_requested=False,
                    error=None,
                    finished_at=None,
                    available_at=now,
                    max_attempts=Job.attempt + max_attempts,
                )
                .execution_options(synchronize_session=False)
            ).rowcount
            if requeued:
                campaign.status, campaign.error, campaign.finished_at = "running", None, None
                campaign.stage = session.scalar(
                    select(func.min(Job.stage)).where(Job.campaign_id == campaign_id, Job.status == "queued")
                )
            session.commit()
            return requeued

    # --- internals ---------------------------------------------------------------------------
    def _retry_at(self, attempt: int, now: dt.datetime) -> dt.datetime:
        """When a job that failed its `attempt`-th try may run again (exponential backoff)."""
        return now + dt.timedelta(seconds=self.retry_backoff_s * 2 ** (attempt - 1))

    def _release(self, session: Session, job: ClaimedJob, **values: Any) -> None:
        """End this attempt's lease with `values`; refused when the attempt is no longer current."""
        if _update_job(session, _fence(job), lease_owner=None, lease_expires_at=None, **values) is None:
            raise StaleAttemptError(f"job {job.id} attempt {job.attempt} is no longer current")

    def _finish(
        self, session: Session, job: ClaimedJob, *, status: JobStatus, error: str | None, now: dt.datetime
    ) -> None:
        self._release(session, job, status=status, error=error, finished_at=now)

    def _insert_result(self, session: Session, job: ClaimedJob, output: JobOutput) -> None:
        values = dict(
            job_key=job.key,
            job_id=job.id,
            campaign_id=job.campaign_id,
            attempt=job.attempt,
            soft_success=output.soft_success,
            params=output.params,
            metrics=output.metrics,
            provenance=output.provenance,
            created_at=utcnow(),
        )
        dialect = postgresql if self.db.dialect == "postgresql" else sqlite
        session.execute(
            dialect.insert(Result).values(**values).on_conflict_do_nothing(index_elements=["job_key"])
        )

    def _advance(self, session: Session, campaign_id: int, now: dt.datetime) -> None:
        """Move the campaign to its lowest unfinished stage, or close it when nothing is left."""
        campaign = session.get(Campaign, campaign_id)
        assert campaign is not None  # locked by the caller
        session.flush()
        next_stage = session.scalar(
            select(func.min(Job.stage)).where(Job.campaign_id == campaign_id, Job.status.in_(UNFINISHED))
        )
        if next_stage is not None:
            if next_stage > campaign.stage:
                campaign.stage = next_stage
            return
        failed_control = session.execute(
            select(Job.kind, Job.error)
            .where(Job.campaign_id == campaign_id, Job.kind.in_(CONTROL_KINDS), Job.status == "failed")
            .order_by(Job.id)
            .limit(1)
        ).first()
        counts = dict(
            session.execute(
                select(Job.status, func.count())
                .where(Job.campaign_id == campaign_id, Job.kind.not_in(CONTROL_KINDS))
                .group_by(Job.status)
            ).all()
        )
        if failed_control is not None:
            campaign.status = "failed"
            campaign.error = f"{failed_control[0]} step failed: {failed_control[1]}"
        elif campaign.status == "cancelling":
            campaign.status = "cancelled"
        elif counts.get("failed") and not counts.get("succeeded"):
            first = session.scalar(
                select(Job.error)
                .where(Job.campaign_id == campaign_id, Job.kind.not_in(CONTROL_KINDS), Job.status == "failed")
                .order_by(Job.id)
                .limit(1)
            )
            campaign.status = "failed"
            campaign.error = f"all {counts['failed']} evaluation jobs failed; the first with: {first}"
        else:
            campaign.status = "succeeded"
        campaign.finished_at = now


def _fence(job: ClaimedJob) -> tuple[Any, ...]:
    return (Job.id == job.id, Job.attempt == job.attempt, Job.status == "running")


def _update_job(
    session: Session, where: Sequence[Any], *, returning: Any = Job.id, **values: Any
) -> Row[Any] | None:
    """One guarded UPDATE of a job row: the returned column, or None when `where` no longer matches."""
    return session.execute(
        update(Job)
        .where(*where)
        .values(**values)
        .returning(returning)
        .execution_options(synchronize_session=False)
    ).first()


def _lock_campaign(session: Session, campaign_id: int) -> Campaign:
    campaign = session.scalar(
        select(Campaign)
        .where(Campaign.id == campaign_id)
        .with_for_update()
        .execution_options(populate_existing=True)
    )
    if campaign is None:
        raise LookupError(f"campaign {campaign_id} does not exist")
    return campaign
