"""/v1/health (no key needed) and /v1/scenarios."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from sqlalchemy import text

from service.api.deps import DbDep, Reader, SettingsDep
from service.api.errors import ApiError
from service.orchestrator import code_version
from service.schemas import HealthOut

router = APIRouter(prefix="/v1", tags=["health"])


@router.get("/health", response_model=HealthOut)
def health(db: DbDep, settings: SettingsDep) -> HealthOut:
    try:
        with db.read_session() as session:
            session.execute(text("SELECT 1"))
    except Exception as exc:
        raise ApiError(503, "Database Unavailable", f"the database does not answer: {exc}") from exc
    return HealthOut(status="ok", version=code_version(), database=db.dialect, executor=settings.executor)


@router.get("/scenarios")
def scenarios(who: Reader) -> list[dict[str, Any]]:
    """The paper's 15 scenario rows with our unambiguous codes (use either as `scenario`)."""
    from da_engine.world.scenario import PAPER_ROW_GROUP, PAPER_SCENARIOS

    return [
        {"label": label, "code": sc.code, "group": PAPER_ROW_GROUP[label]}
        for label, sc in PAPER_SCENARIOS.items()
    ]
