"""/v1/keys: API key management (admin scope). Secrets are returned once, at creation."""

from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import select

from service.api.deps import Admin, ReadSession, WriteSession
from service.api.errors import not_found
from service.db.models import ApiKey, utcnow
from service.schemas import KeyIn, KeyOut
from service.security import create_key

router = APIRouter(prefix="/v1/keys", tags=["keys"])


def _out(row: ApiKey, secret: str | None = None) -> KeyOut:
    return KeyOut(id=row.id, name=row.name, prefix=row.prefix, scopes=row.scopes.split(","), secret=secret)


@router.post("", status_code=201, response_model=KeyOut)
def create(body: KeyIn, who: Admin, session: WriteSession) -> KeyOut:
    row, secret = create_key(session, body.name, list(body.scopes))
    session.commit()
    return _out(row, secret)


@router.get("", response_model=list[KeyOut])
def list_keys(who: Admin, session: ReadSession) -> list[KeyOut]:
    rows = session.scalars(select(ApiKey).where(ApiKey.revoked_at.is_(None)).order_by(ApiKey.id))
    return [_out(r) for r in rows]


@router.delete("/{key_id}", status_code=204)
def revoke(key_id: int, request: Request, who: Admin, session: WriteSession) -> None:
    row = session.get(ApiKey, key_id)
    if row is None or row.revoked_at is not None:
        raise not_found("API key", key_id)
    row.revoked_at = utcnow()
    session.commit()
    # Refused from the next request on here; other API processes drop it within their cache's ttl_s.
    request.app.state.principal_cache.forget(key_id)
