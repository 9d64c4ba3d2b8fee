"""API keys: random secrets shown once, stored only as sha256, with read / write / admin scopes."""

from __future__ import annotations

import hashlib
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.db.models import ApiKey

SCOPES = ("read", "write", "admin")
KEY_PREFIX = "dal_"


@dataclass(frozen=True)
class Principal:
    """The authenticated caller of one request."""

    key_id: int
    name: str
    scopes: frozenset[str]

    def allows(self, scope: str) -> bool:
        # admin implies write implies read
        rank = SCOPES.index(scope)
        return any(SCOPES.index(s) >= rank for s in self.scopes)


def hash_key(secret: str) -> str:
    # The secrets are 32 random bytes, so a fast hash is enough (no dictionary to brute-force).
    return hashlib.sha256(secret.encode()).hexdigest()


def parse_scopes(scopes: list[str] | str) -> list[str]:
    items = scopes.split(",") if isinstance(scopes, str) else scopes
    clean = [s.strip() for s in items if s.strip()]
    bad = [s for s in clean if s not in SCOPES]
    if bad or not clean:
        raise ValueError(f"scopes: {bad or 'empty'} not accepted; use one or more of {list(SCOPES)}")
    return clean


def create_key(session: Session, name: str, scopes: list[str] | str) -> tuple[ApiKey, str]:
    """Insert a new key; returns the row and the secret (the only time it exists in clear)."""
    secret = KEY_PREFIX + secrets.token_urlsafe(32)
    row = ApiKey(
        name=name, prefix=secret[:12], key_hash=hash_key(secret), scopes=",".join(parse_scopes(scopes))
    )
    session.add(row)
    session.flush()
    return row, secret


def authenticate(session: Session, secret: str) -> Principal | None:
    row = session.scalar(
        select(ApiKey).where(ApiKey.key_hash == hash_key(secret), ApiKey.revoked_at.is_(None))
    )
    if row is None:
        return None
    return Principal(key_id=row.id, name=row.name, scopes=frozenset(row.scopes.split(",")))


def bootstrap_admin_key(session: Session, key_file: Path) -> str | None:
    """On the very first start, create an admin key and write it to an owner-only file.

    Runs under the startup lock, so of several processes starting at once exactly one creates it.
    Returns the secret when it was created now (the caller prints it once), else None.
    """
    if session.scalar(select(func.count()).select_from(ApiKey)):
        return None
    _, secret = create_key(session, "bootstrap-admin", list(SCOPES))
    key_file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secret + "\n")
    os.chmod(key_file, 0o600)  # O_CREAT's mode does not apply to a file that already existed
    return secret
