"""/v1/results: the wide params/metrics table with filter, sort, cursor pagination and CSV export."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from sqlalchemy import func, select

from service.api.deps import Reader, ReadSession, SettingsDep
from service.api.errors import not_found
from service.api.pagination import SortKey, column_key, paginate
from service.db.models import Job, Result
from service.schemas import Page, ResultOut

router = APIRouter(prefix="/v1/results", tags=["results"])
SORTS = {
    "id": column_key(Result.id),
    "created_at": column_key(Result.created_at),
    # Training and probe results have no soft success; they sort below every score.
    "soft_success": SortKey(
        func.coalesce(Result.soft_success, -1.0), lambda r: -1.0 if r.soft_success is None else r.soft_success
    ),
}


def result_row(result: Result) -> dict[str, Any]:
    """One flat row: identifiers, headline metrics, failure counts and the job's parameters."""
    metrics = result.metrics or {}
    row: dict[str, Any] = {
        "result_id": result.id,
        "campaign_id": result.campaign_id,
        "job_id": result.job_id,
        "job_key": result.job_key,
        "label": result.provenance.get("label"),
        "soft_success": result.soft_success,
        "success_rate": metrics.get("scenarios", [{}])[0].get("success_rate")
        if metrics.get("scenarios")
        else None,
        "trials": metrics.get("trials"),
        "seed": result.provenance.get("seed"),
        "model": result.provenance.get("model"),
        "policy": str(result.provenance.get("policy")),
    }
    for maneuver, count in sorted(metrics.get("failures_by_maneuver", {}).items()):
        row[f"failures_{maneuver}"] = count
    for key, value in sorted(result.params.items()):
        row[f"param_{key}"] = " + ".join(value) if isinstance(value, list) else value
    return row


@router.get(
    "",
    response_model=Page[ResultOut],
    responses={200: {"content": {"text/csv": {}}, "description": "JSON page, or CSV with format=csv"}},
)
def list_results(
    request: Request,
    who: Reader,
    session: ReadSession,
    settings: SettingsDep,
    campaign_id: int | None = None,
    job_id: int | None = None,
    min_soft_success: float | None = None,
    max_soft_success: float | None = None,
    sort: str = "id",
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1)] = 100,
    format: Literal["json", "csv"] | None = None,
) -> Any:
    stmt = select(Result)
    if campaign_id is not None:
        # Through the campaign's jobs: a result reused from an earlier campaign belongs to both.
        stmt = stmt.join(Job, Job.key == Result.job_key).where(Job.campaign_id == campaign_id)
    if job_id is not None:
        stmt = stmt.where(Result.job_id == job_id)
    if min_soft_success is not None:
        stmt = stmt.where(Result.soft_success >= min_soft_success)
    if max_soft_success is not None:
        stmt = stmt.where(Result.soft_success <= max_soft_success)
    wants_csv = format == "csv" or (format is None and "text/csv" in request.headers.get("accept", ""))
    # A CSV export is one file: up to a whole campaign's rows, not one page.
    page_size = settings.max_campaign_jobs if wants_csv else min(limit, settings.page_size_max)
    rows, next_cursor = paginate(
        session, stmt, sort=sort, columns=SORTS, id_column=Result.id, cursor=cursor, limit=page_size
    )
    if wants_csv:
        name = f"results-campaign-{campaign_id}.csv" if campaign_id is not None else "results.csv"
        return StreamingResponse(
            _csv([result_row(r) for r in rows]),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{name}"'},
        )
    return Page[ResultOut](items=[ResultOut.model_validate(r) for r in rows], next_cursor=next_cursor)


def _csv(rows: list[dict[str, Any]]) -> Iterator[str]:
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns))
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    yield buffer.getvalue()


@router.get("/{result_id}", response_model=ResultOut)
def get_result(result_id: int, who: Reader, session: ReadSession) -> ResultOut:
    result = session.get(Result, result_id)
    if result is None:
        raise not_found("result", result_id)
    return ResultOut.model_validate(result)
