"""Request dependencies: database sessions, settings, the authenticated principal and its scope.

FastAPI runs every plain `def` dependency in the thread pool, one hop each (a generator: two), and
under concurrency each hop waits for a thread and for the GIL. So everything here that does no I/O is
`async def`, and what does I/O (a key lookup on a cache miss, closing a session) takes one hop itself;
the polled campaign read on SQLite takes none (`in_read_connection`).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated, TypeVar

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Connection
from sqlalchemy.orm import Session

from service.api.errors import ApiError
from service.db.session import Database
from service.security import Principal, authenticate
from service.settings import Settings

WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
T = TypeVar("T")


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_db(request: Request) -> Database:
    return request.app.state.db


@contextlib.asynccontextmanager
async def _closing(session: Session) -> AsyncIterator[Session]:
    # Opening a session does no I/O (it connects on first use); closing returns its connection.
    try:
        yield session
    finally:
        await run_in_threadpool(session.close)


async def read_session(db: Annotated[Database, Depends(get_db)]) -> AsyncIterator[Session]:
    async with _closing(db.read_session()) as session:
        yield session


async def write_session(db: Annotated[Database, Depends(get_db)]) -> AsyncIterator[Session]:
    async with _closing(db.session()) as session:
        yield session


async def in_read_connection(db: Database, read: Callable[[Connection], T]) -> T:
    """Run a short `read(conn)` on a connection opened and closed around it: on SQLite on the event
    loop itself (`Database.loop_reader` says why), elsewhere in the thread pool, one hop for the whole
    read (async endpoints also validate their answer without another hop). A Core connection, not a
    session: for a few Core queries the ORM's execution path costs more than they do.
    """
    if db.loop_reader is not None:
        with db.loop_reader.connect() as conn:
            return read(conn)

    def run() -> T:
        with db.engine.connect() as conn:
            return read(conn)

    return await run_in_threadpool(run)


class WriteRateLimiter:
    """Token bucket per API key: `per_minute` writes, refilled continuously (one process's view)."""

    def __init__(self, per_minute: int) -> None:
        self.rate = per_minute / 60.0
        self.capacity = float(per_minute)
        self._buckets: dict[int, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, key_id: int) -> float | None:
        """None when allowed, else seconds until the next write is."""
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(key_id, (self.capacity, now))
            tokens = min(self.capacity, tokens + (now - last) * self.rate)
            if tokens < 1:
                self._buckets[key_id] = (tokens, now)
                return (1 - tokens) / self.rate
            self._buckets[key_id] = (tokens - 1, now)
            return None


def _presented_key(request: Request) -> str | None:
    auth = request.headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip() or None
    return request.headers.get("x-api-key") or None


class PrincipalCache:
    """Authenticated keys for `ttl_s` seconds, so a hot GET costs no key lookup.

    Revoking a key through this process's API drops it at once (`forget`); an API process that did
    not serve the revoke (several replicas on one database) keeps accepting it for at most `ttl_s`.
    """

    def __init__(self, ttl_s: float = 5.0) -> None:
        self.ttl_s = ttl_s
        self._entries: dict[str, tuple[float, Principal]] = {}
        self._lock = threading.Lock()
        # Bumped by `forget`: a lookup that read the key before a revocation committed must not put
        # it back afterwards, so `put` takes the generation its lookup started in.
        self.generation = 0

    def get(self, secret: str) -> Principal | None:
        with self._lock:
            hit = self._entries.get(secret)
        return hit[1] if hit is not None and time.monotonic() - hit[0] < self.ttl_s else None

    def put(self, secret: str, who: Principal, generation: int) -> None:
        with self._lock:
            if generation != self.generation:
                return
            if len(self._entries) > 10_000:  # bounded: unknown keys are never stored, valid ones are few
                self._entries.clear()
            self._entries[secret] = (time.monotonic(), who)

    def forget(self, key_id: int) -> None:
        """Drop every cached secret of key `key_id` (called once its revocation is committed)."""
        with self._lock:
            self.generation += 1
            self._entries = {s: e for s, e in self._entries.items() if e[1].key_id != key_id}


def _authenticate(db: Database, secret: str) -> Principal | None:
    with db.read_session() as session:
        return authenticate(session, secret)


async def _principal(request: Request) -> Principal:
    # A plain coroutine, not a dependency of `require`'s: FastAPI solves every dependency (and its
    # own sub-dependencies) anew on each request, which costs more than the cached lookup itself.
    secret = _presented_key(request)
    if secret is None:
        raise ApiError(
            401,
            "Unauthorized",
            "this endpoint needs an API key: send 'Authorization: Bearer <key>' "
            "(the bootstrap admin key is in the server's data directory, admin.key)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    cache: PrincipalCache = request.app.state.principal_cache
    if (cached := cache.get(secret)) is not None:
        return cached
    generation = cache.generation
    found = await run_in_threadpool(_authenticate, request.app.state.db, secret)
    if found is None:
        raise ApiError(
            401, "Unauthorized", "the API key is unknown or revoked", headers={"WWW-Authenticate": "Bearer"}
        )
    cache.put(secret, found, generation)
    return found


def require(scope: str) -> Callable[..., Awaitable[Principal]]:
    """Dependency: the caller's key must carry `scope`; writes also pass the rate limit."""

    async def check(request: Request) -> Principal:
        who = await _principal(request)
        if not who.allows(scope):
            raise ApiError(
                403,
                "Forbidden",
                f"the key {who.name!r} has scopes {sorted(who.scopes)}; this endpoint needs {scope!r}",
            )
        if scope != "read" and request.method in WRITE_METHODS:  # compute-only POSTs are not writes
            wait = request.app.state.rate_limiter.take(who.key_id)
            if wait is not None:
                per_minute = request.app.state.settings.write_rate_per_minute
                raise ApiError(
                    429,
                    "Too Many Requests",
                    f"more than write_rate_per_minute={per_minute} writes "
                    f"with this key; retry in {wait:.1f} s",
                    limit="write_rate_per_minute",
                    headers={"Retry-After": str(max(1, round(wait)))},
                )
        return who

    return check


Reader = Annotated[Principal, Depends(require("read"))]
Writer = Annotated[Principal, Depends(require("write"))]
Admin = Annotated[Principal, Depends(require("admin"))]
ReadSession = Annotated[Session, Depends(read_session)]
WriteSession = Annotated[Session, Depends(write_session)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
DbDep = Annotated[Database, Depends(get_db)]
