"""/v1/jobs: list with filters, inspect, cancel one job."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import select

from service.api.deps import DbDep, Reader, ReadSession, SettingsDep, Writer
from service.api.errors import not_found
from service.api.pagination import column_key, paginate
from service.db.models import Job
from service.jobs.queue import JobQueue
from service.schemas import JobOut, JobStatus, Page

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
SORTS = {"id": column_key(Job.id), "created_at": column_key(Job.created_at)}


@router.get("", response_model=Page[JobOut])
def list_jobs(
    who: Reader,
    session: ReadSession,
    settings: SettingsDep,
    campaign_id: int | None = None,
    status: JobStatus | None = None,
    kind: str | None = None,
    sort: str = "id",
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1)] = 100,
) -> Page[JobOut]:
    stmt = select(Job)
    if campaign_id is not None:
        stmt = stmt.where(Job.campaign_id == campaign_id)
    if status is not None:
        stmt = stmt.where(Job.status == status)
    if kind is not None:
        stmt = stmt.where(Job.kind == kind)
    rows, next_cursor = paginate(
        session,
        stmt,
        sort=sort,
        columns=SORTS,
        id_column=Job.id,
        cursor=cursor,
        limit=min(limit, settings.page_size_max),
    )
    return Page[JobOut](items=[JobOut.model_validate(r) for r in rows], next_cursor=next_cursor)


@router.get("/{job_id}", response_model=JobOut)
def get_job(job_id: int, who: Reader, session: ReadSession) -> JobOut:
    job = session.get(Job, job_id)
    if job is None:
        raise not_found("job", job_id)
    return JobOut.model_validate(job)


@router.post("/{job_id}/cancel", response_model=JobOut)
def cancel_job(job_id: int, who: Writer, db: DbDep, settings: SettingsDep) -> JobOut:
    """Queued: cancelled at once. Running: stops at its next trial boundary."""
    queue = JobQueue(db, lease_s=settings.lease_s, retry_backoff_s=settings.retry_backoff_s)
    try:
        queue.cancel_job(job_id)
    except LookupError:
        raise not_found("job", job_id) from None
    with db.read_session() as session:
        return JobOut.model_validate(session.get(Job, job_id))
