"""/v1/artifacts: plots and rollouts written by jobs, as metadata and as files."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse
from sqlalchemy import select

from service.api.deps import Reader, ReadSession, SettingsDep
from service.api.errors import ApiError, not_found
from service.api.pagination import column_key, paginate
from service.db.models import Artifact
from service.schemas import ArtifactOut, Page

router = APIRouter(prefix="/v1/artifacts", tags=["artifacts"])
SORTS = {"id": column_key(Artifact.id)}


@router.get("", response_model=Page[ArtifactOut])
def list_artifacts(
    who: Reader,
    session: ReadSession,
    settings: SettingsDep,
    campaign_id: int | None = None,
    kind: str | None = None,
    cursor: str | None = None,
    limit: Annotated[int, Query(ge=1)] = 100,
) -> Page[ArtifactOut]:
    stmt = select(Artifact)
    if campaign_id is not None:
        stmt = stmt.where(Artifact.campaign_id == campaign_id)
    if kind is not None:
        stmt = stmt.where(Artifact.kind == kind)
    rows, next_cursor = paginate(
        session,
        stmt,
        sort="id",
        columns=SORTS,
        id_column=Artifact.id,
        cursor=cursor,
        limit=min(limit, settings.page_size_max),
    )
    return Page[ArtifactOut](items=[ArtifactOut.model_validate(r) for r in rows], next_cursor=next_cursor)


@router.get("/{artifact_id}", response_model=ArtifactOut)
def get_artifact(artifact_id: int, who: Reader, session: ReadSession) -> ArtifactOut:
    row = session.get(Artifact, artifact_id)
    if row is None:
        raise not_found("artifact", artifact_id)
    return ArtifactOut.model_validate(row)


@router.get("/{artifact_id}/content", response_class=FileResponse)
def get_artifact_content(
    artifact_id: int, who: Reader, session: ReadSession, settings: SettingsDep
) -> FileResponse:
    row = session.get(Artifact, artifact_id)
    if row is None:
        raise not_found("artifact", artifact_id)
    root = settings.artifacts_dir.resolve()
    path = (root / row.path).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        raise ApiError(
            410, "Gone", f"artifact {artifact_id}'s file {row.path} is no longer in the data directory"
        )
    return FileResponse(path, media_type=row.media_type, filename=row.name)
