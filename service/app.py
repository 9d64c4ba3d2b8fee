"""`create_app(settings)`: the FastAPI application, its startup (migrations, bootstrap key, executor)."""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api import (
    artifacts,
    campaigns,
    concepts,
    features,
    health,
    jobs,
    keys,
    metrics,
    models,
    policies,
    results,
)
from service.api.deps import PrincipalCache, WriteRateLimiter
from service.api.errors import PROBLEM_JSON, install_error_handlers
from service.db.session import Database
from service.jobs.executors import Executor, make_executor
from service.jobs.runners import WorkerResources
from service.observability import HttpMetricsMiddleware
from service.orchestrator import code_version
from service.security import bootstrap_admin_key
from service.settings import Settings, get_settings

log = logging.getLogger("dalab.api")


def initialise_database(settings: Settings, db: Database) -> str | None:
    """Migrate to head and create the bootstrap admin key, both under the startup lock.

    Returns the new admin secret on the very first start (print it once), else None.
    """
    created: list[str] = []

    def bootstrap(session: Any) -> None:
        secret = bootstrap_admin_key(session, settings.resolved_key_file)
        if secret is not None:
            created.append(secret)

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    db.migrate(then=bootstrap)
    return created[0] if created else None


class BodyLimitMiddleware:
    """Refuse request bodies over `max_upload_bytes` before they are buffered (413 naming the limit)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(send, int(declared))
            return
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise _TooLarge(seen)
            return message

        try:
            await self.app(scope, counted, send)
        except _TooLarge as exc:
            await self._refuse(send, exc.size)

    async def _refuse(self, send: Send, size: int) -> None:
        import json

        body = json.dumps(
            {
                "type": "about:blank",
                "title": "Limit Exceeded",
                "status": 413,
                "limit": "max_upload_bytes",
                "detail": f"the request body has {size}+ bytes, more than max_upload_bytes="
                f"{self.max_bytes}; send fewer or smaller frames",
            }
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", PROBLEM_JSON.encode()),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    def __init__(self, size: int) -> None:
        self.size = size


def create_app(settings: Settings | None = None, *, run_executor: bool = True) -> FastAPI:
    settings = settings or get_settings()
    db = Database(settings.resolved_database_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        secret = initialise_database(settings, db)
        if secret is not None:
            # Printed exactly once, on the first start; the owner-only key file keeps it afterwards.
            print(
                f"dalab: created the bootstrap admin API key (also in {settings.resolved_key_file}):\n"
                f"{secret}",
                flush=True,
            )
        executor: Executor | None = make_executor(settings, db) if run_executor else None
        if executor is not None:
            executor.start()
        app.state.executor = executor
        # What exists now (routes, schemas, ORM mappers: ~10^5 objects) lives as long as the app. A full
        # collection of the cyclic GC traverses all of it and holds the GIL meanwhile (~50 ms, every few
        # thousand requests): every request in flight waits. Frozen, full collections skip it. (No
        # collection first: it would cost a full pass per start, to free the ~10^3 objects of garbage.)
        gc.freeze()
        try:
            yield
        finally:
            gc.unfreeze()  # collectable again once stopped (tests start many apps in one process)
            if executor is not None:
                executor.stop()
            db.dispose()

    app = FastAPI(
        title="Drive Anywhere Lab",
        version=code_version(),
        summary="Concept experiments on end-to-end driving policies through foundation-model features.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.rate_limiter = WriteRateLimiter(settings.write_rate_per_minute)
    app.state.principal_cache = PrincipalCache()
    app.state.resources = WorkerResources(settings, db)  # the API's own model/LLM cache (dry runs, uploads)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes)
    app.add_middleware(HttpMetricsMiddleware)  # outermost: its timing includes the body-limit check
    install_error_handlers(app)
    # Polled reads first: each request is matched against the routers in this order, and every
    # router it passes costs its routes' matching (a fifth of a campaign GET's CPU when it came 8th).
    # No two routers' paths overlap, so the order changes nothing else but the OpenAPI listing's.
    for module in (
        campaigns,
        jobs,
        results,
        artifacts,
        health,
        metrics,
        models,
        policies,
        keys,
        concepts,
        features,
    ):
        app.include_router(module.router)
    return app
