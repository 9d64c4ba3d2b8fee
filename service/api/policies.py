"""/v1/policies: registered driving-policy checkpoints (plus whatever the engine ships)."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from service.api.deps import Reader, ReadSession, Writer, WriteSession
from service.api.errors import ApiError
from service.db.models import Policy
from service.schemas import PolicyIn, PolicyOut

router = APIRouter(prefix="/v1/policies", tags=["policies"])


@router.get("", response_model=list[PolicyOut])
def list_policies(who: Reader, session: ReadSession) -> list[PolicyOut]:
    return [PolicyOut.model_validate(p) for p in session.scalars(select(Policy).order_by(Policy.id))]


@router.post("", status_code=201, response_model=PolicyOut)
def register_policy(body: PolicyIn, who: Writer, session: WriteSession) -> PolicyOut:
    row = Policy(
        name=body.name,
        model_id=body.model_id,
        checkpoint=body.checkpoint,
        description=body.description,
        provenance={"registered_by": who.name},
    )
    session.add(row)
    try:
        session.commit()
    except IntegrityError:
        raise ApiError(409, "Conflict", f"policy {body.name!r} is already registered") from None
    return PolicyOut.model_validate(row)
