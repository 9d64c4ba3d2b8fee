"""/v1/models: built-in model ids and models registered from local checkpoints."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from service.api.deps import Reader, ReadSession, Writer, WriteSession
from service.api.errors import ApiError
from service.db.models import RegisteredModel
from service.schemas import ModelIn, ModelOut

router = APIRouter(prefix="/v1/models", tags=["models"])


def builtin_models() -> list[ModelOut]:
    from da_engine.models import RANDOM_PRESETS

    out = [
        ModelOut(
            model_id="mini",
            family="clip",
            source="built-in (shipped weights)",
            builtin=True,
            description="the built-in CPU model (MiniLM text tower)",
        )
    ]
    out += [
        ModelOut(
            model_id=f"random:{name}",
            family=None,
            source="random init",
            builtin=True,
            description="seeded random weights, for tests and benchmarks",
        )
        for name in RANDOM_PRESETS
    ]
    return out


@router.get("", response_model=list[ModelOut])
def list_models(who: Reader, session: ReadSession) -> list[ModelOut]:
    registered = [
        ModelOut(
            model_id=r.model_id, family=r.family, source=r.source, builtin=False, description=r.description
        )
        for r in session.scalars(select(RegisteredModel).order_by(RegisteredModel.id))
    ]
    return builtin_models() + registered


@router.post("", status_code=201, response_model=ModelOut)
def register_model(body: ModelIn, who: Writer, session: WriteSession) -> ModelOut:
    if body.model_id == "mini" or body.model_id.startswith("random:") or ":" in body.model_id:
        raise ApiError(
            422,
            "Invalid Request",
            f"model_id: {body.model_id!r} is reserved; pick a plain name such as 'clip-b16-local'",
        )
    session.add(
        RegisteredModel(
            model_id=body.model_id, family=body.family, source=body.source, description=body.description
        )
    )
    try:
        session.commit()
    except IntegrityError:
        raise ApiError(409, "Conflict", f"model_id {body.model_id!r} is already registered") from None
    return ModelOut(
        model_id=body.model_id,
        family=body.family,
        source=body.source,
        builtin=False,
        description=body.description,
    )
