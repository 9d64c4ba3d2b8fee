"""/v1/campaigns: create (202 + Location, Idempotency-Key), list, inspect, follow (SSE), cancel, resume."""

from __future__ import annotations

import asyncio
import hashlib
import json
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, StreamingResponse
from sqlalchemy import Connection, Row, bindparam, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service import orchestrator
from service.api.deps import DbDep, Reader, ReadSession, SettingsDep, Writer, in_read_connection
from service.api.errors import ApiError, not_found
from service.api.pagination import column_key, paginate
from service.db.models import Campaign, ConceptSet, IdempotencyRecord
from service.jobs.queue import JobQueue
from service.schemas import (
    TERMINAL_CAMPAIGN,
    CampaignCreate,
    CampaignOut,
    CancelOut,
    ConceptSetOut,
    DryRunOut,
    Page,
    PlannedJob,
    ResumeIn,
)

router = APIRouter(prefix="/v1/campaigns", tags=["campaigns"])
SORTS = {"created_at": column_key(Campaign.created_at), "id": column_key(Campaign.id)}
# Built once, like `orchestrator.progress`'s query: `session.get` builds its statement on every call.
_CAMPAIGN_BY_ID = select(Campaign).where(Campaign.id == bindparam("campaign_id"))
# The campaign as one Core row, less what `campaign_out` does not read (`summary` grows with the
# campaign): for the polled GET, ORM instance loading costs more than the query.
_CAMPAIGN_ROW = select(*(c for c in Campaign.__table__.c if c.name not in ("summary", "owner_key_id"))).where(
    Campaign.__table__.c.id == bindparam("campaign_id")
)


def campaign_out(campaign: Campaign | Row[Any], session: Session | Connection) -> CampaignOut:
    base = f"/v1/campaigns/{campaign.id}"
    return CampaignOut(
        id=campaign.id,
        name=campaign.name,
        kind=campaign.kind,
        status=campaign.status,  # type: ignore[arg-type]
        stage=campaign.stage,
        model=campaign.model_id,
        policy=campaign.policy,
        seed=campaign.seed,
        request=campaign.request,
        error=campaign.error,
        progress=orchestrator.progress(session, [campaign.id])[campaign.id],
        created_at=campaign.created_at,
        updated_at=campaign.updated_at,
        finished_at=campaign.finished_at,
        links={
            "self": base,
            "events": f"{base}/events",
            "summary": f"{base}/summary",
            "concept_sets": f"{base}/concept-sets",
            "jobs": f"/v1/jobs?campaign_id={campaign.id}",
            "results": f"/v1/results?campaign_id={campaign.id}",
            "results_csv": f"/v1/results?campaign_id={campaign.id}&format=csv",
            "artifacts": f"/v1/artifacts?campaign_id={campaign.id}",
        },
    )


def _get(session: Session, campaign_id: int) -> Campaign:
    campaign = session.scalars(_CAMPAIGN_BY_ID, {"campaign_id": campaign_id}).one_or_none()
    if campaign is None:
        raise not_found("campaign", campaign_id)
    return campaign


def _dry_run(request: Request, body: CampaignCreate, settings: Any) -> DryRunOut:
    resources = request.app.state.resources
    model_id = body.model or settings.model_id
    planner = orchestrator.Planner(settings, resources.llm(), resources.model(model_id))
    plan = planner.plan(body, model_id=model_id, policy=body.policy or settings.policy)
    jobs = [
        PlannedJob(key=j.key, kind=j.kind, stage=j.stage, label=j.label, config=j.config) for j in plan.jobs
    ]
    sets = [
        ConceptSetOut(role=s.role, concepts=s.concepts, removed=s.removed, provenance=s.provenance)
        for s in plan.concept_sets
    ]
    return DryRunOut(
        kind=body.kind, job_count=sum(j.kind != "summarize" for j in jobs), concept_sets=sets, jobs=jobs
    )


def _replay(record: IdempotencyRecord, request_hash: str) -> JSONResponse:
    if record.request_hash != request_hash:
        raise ApiError(
            422,
            "Idempotency-Key Reused",
            f"Idempotency-Key {record.key!r} was first used with a different request body; use a "
            "new key for a new request",
        )
    headers = {"Location": record.location} if record.location else None
    return JSONResponse(record.body, status_code=record.status_code, headers=headers)


@router.post(
    "",
    status_code=202,
    response_model=CampaignOut,
    responses={200: {"model": DryRunOut, "description": "dry_run: the plan, nothing queued"}},
)
def create_campaign(
    body: CampaignCreate,
    request: Request,
    who: Writer,
    db: DbDep,
    settings: SettingsDep,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> Any:
    if body.budget is not None and body.budget > settings.max_campaign_jobs:
        raise ApiError(
            422,
            "Limit Exceeded",
            f"budget={body.budget} is more than max_campaign_jobs={settings.max_campaign_jobs}",
            limit="max_campaign_jobs",
        )
    if body.dry_run:
        return JSONResponse(_dry_run(request, body, settings).model_dump(mode="json"), status_code=200)
    request_hash = hashlib.sha256(
        json.dumps(body.model_dump(mode="json"), sort_keys=True).encode()
    ).hexdigest()

    def find(session: Session) -> IdempotencyRecord | None:
        return session.scalar(
            select(IdempotencyRecord).where(
                IdempotencyRecord.api_key_id == who.key_id, IdempotencyRecord.key == idempotency_key
            )
        )

    with db.session() as session:
        if idempotency_key is not None and (record := find(session)) is not None:
            return _replay(record, request_hash)
        campaign = orchestrator.create_campaign(session, body, settings, who.key_id)
        out = campaign_out(campaign, session).model_dump(mode="json")
        location = f"/v1/campaigns/{campaign.id}"
        if idempotency_key is not None:
            session.add(
                IdempotencyRecord(
                    api_key_id=who.key_id,
                    key=idempotency_key,
                    request_hash=request_hash,
                    status_code=202,
                    body=out,
                    location=location,
                )
            )
        try:
            session.commit()
        except IntegrityError:  # a concurrent request with the same key won the race
            session.rollback()
            record = find(session)
            if record is None:
                raise
            return _replay(record, request_hash)
    return JSONResponse(out, status_code=202, headers={"Location": location})


@router.get("", response_model=Page[CampaignOut])
def list_campaigns(
    who: Reader,
    session: ReadSession,
    settings: SettingsDep,
    status: str | None = None,
    kind: str | None = None,
    sort: str = "-created_at",
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1)] = 50,
) -> Page[CampaignOut]:
    stmt = select(Campaign)
    if status is not None:
        stmt = stmt.where(Campaign.status == status)
    if kind is not None:
        stmt = stmt.where(Campaign.kind == kind)
    rows, next_cursor = paginate(
        session,
        stmt,
        sort=sort,
        columns=SORTS,
        id_column=Campaign.id,
        cursor=cursor,
        limit=min(limit, settings.page_size_max),
    )
    return Page[CampaignOut](items=[campaign_out(c, session) for c in rows], next_cursor=next_cursor)


@router.get("/{campaign_id}", response_model=CampaignOut)
async def get_campaign(campaign_id: int, who: Reader, db: DbDep) -> CampaignOut:
    # The hot read path (every client polls it while waiting): at most one thread-pool hop in all.
    def read(conn: Connection) -> CampaignOut:
        row = conn.execute(_CAMPAIGN_ROW, {"campaign_id": campaign_id}).one_or_none()
        if row is None:
            raise not_found("campaign", campaign_id)
        return campaign_out(row, conn)

    return await in_read_connection(db, read)


@router.get("/{campaign_id}/summary")
def get_summary(campaign_id: int, who: Reader, session: ReadSession) -> dict[str, Any]:
    campaign = _get(session, campaign_id)
    if campaign.summary is None:
        raise ApiError(
            409,
            "Not Ready",
            f"campaign {campaign_id} is {campaign.status}; its summary is written "
            "when every evaluation job has finished (follow /events or poll the campaign)",
        )
    return campaign.summary


@router.get("/{campaign_id}/concept-sets", response_model=list[ConceptSetOut])
def get_concept_sets(campaign_id: int, who: Reader, session: ReadSession) -> list[ConceptSetOut]:
    _get(session, campaign_id)
    rows = session.scalars(
        select(ConceptSet).where(ConceptSet.campaign_id == campaign_id).order_by(ConceptSet.id)
    )
    return [ConceptSetOut.model_validate(row) for row in rows]


@router.post("/{campaign_id}/cancel", response_model=CancelOut)
def cancel_campaign(campaign_id: int, who: Writer, db: DbDep, settings: SettingsDep) -> CancelOut:
    queue = JobQueue(db, lease_s=settings.lease_s, retry_backoff_s=settings.retry_backoff_s)
    try:
        report = queue.cancel_campaign(campaign_id)
    except LookupError:
        raise not_found("campaign", campaign_id) from None
    return CancelOut(
        campaign_id=campaign_id, status=report.status, cancelled=report.cancelled, stopping=report.stopping
    )


@router.post("/{campaign_id}/resume", response_model=CampaignOut)
def resume_campaign(
    campaign_id: int, who: Writer, db: DbDep, settings: SettingsDep, body: ResumeIn | None = None
) -> CampaignOut:
    queue = JobQueue(db, lease_s=settings.lease_s, retry_backoff_s=settings.retry_backoff_s)
    try:
        queue.resume_campaign(
            campaign_id, retry_failed=(body or ResumeIn()).retry_failed, max_attempts=settings.max_attempts
        )
    except LookupError:
        raise not_found("campaign", campaign_id) from None
    with db.read_session() as session:
        return campaign_out(_get(session, campaign_id), session)


@router.get(
    "/{campaign_id}/events",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/event-stream": {}}, "description": "progress events"}},
)
async def campaign_events(
    campaign_id: int, request: Request, who: Reader, db: DbDep, settings: SettingsDep
) -> StreamingResponse:
    """Server-sent events: `progress` whenever status or job counts change, then one `done`."""

    def snapshot() -> dict[str, Any]:
        with db.read_session() as session:
            campaign = _get(session, campaign_id)
            progress = orchestrator.progress(session, [campaign_id])[campaign_id]
            return {
                "id": campaign_id,
                "status": campaign.status,
                "stage": campaign.stage,
                "error": campaign.error,
                "progress": progress.model_dump(),
            }

    first = await run_in_threadpool(snapshot)  # 404 before the stream starts

    async def stream() -> Any:
        last: dict[str, Any] | None = None
        state = first
        idle = 0.0
        while True:
            if state != last:
                yield f"event: progress\ndata: {json.dumps(state)}\n\n"
                last, idle = state, 0.0
            if state["status"] in TERMINAL_CAMPAIGN:
                yield f"event: done\ndata: {json.dumps(state)}\n\n"
                return
            await asyncio.sleep(settings.poll_s)
            idle += settings.poll_s
            if idle >= 15:  # keep proxies from closing a quiet stream
                yield ": keep-alive\n\n"
                idle = 0.0
            if await request.is_disconnected():
                return
            state = await run_in_threadpool(snapshot)

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
