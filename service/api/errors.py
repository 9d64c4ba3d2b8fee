"""Every error leaves the API as RFC 9457 problem+json with a message a person can act on."""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.jobs.queue import CampaignStateError
from service.orchestrator import LimitError
from service.uploads import UploadError

log = logging.getLogger("dalab.api")
PROBLEM_JSON = "application/problem+json"


class ApiError(Exception):
    def __init__(
        self,
        status: int,
        title: str,
        detail: str,
        *,
        limit: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status, self.title, self.detail, self.limit, self.headers = status, title, detail, limit, headers


def problem(
    status: int,
    title: str,
    detail: str,
    request: Request,
    *,
    limit: str | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": title,
        "status": status,
        "detail": detail,
        "instance": request.url.path,
    }
    if limit is not None:
        body["limit"] = limit
    return JSONResponse(body, status_code=status, media_type=PROBLEM_JSON, headers=headers)


def not_found(what: str, ident: object) -> ApiError:
    return ApiError(404, "Not Found", f"{what} {ident} does not exist")


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return problem(exc.status, exc.title, exc.detail, request, limit=exc.limit, headers=exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        title = {404: "Not Found", 405: "Method Not Allowed"}.get(exc.status_code, "HTTP Error")
        return problem(
            exc.status_code, title, str(exc.detail), request, headers=getattr(exc, "headers", None)
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
            parts.append(f"{where}: {err.get('msg')}")
        return problem(422, "Invalid Request", "; ".join(parts), request)

    @app.exception_handler(LimitError)
    async def _limit(request: Request, exc: LimitError) -> JSONResponse:
        return problem(422, "Limit Exceeded", str(exc), request, limit=exc.limit)

    @app.exception_handler(UploadError)
    async def _upload(request: Request, exc: UploadError) -> JSONResponse:
        title = "Limit Exceeded" if exc.limit else "Invalid Upload"
        return problem(exc.status, title, str(exc), request, limit=exc.limit)

    @app.exception_handler(CampaignStateError)
    async def _state(request: Request, exc: CampaignStateError) -> JSONResponse:
        return problem(409, "Conflict", str(exc), request)

    @app.exception_handler(ValueError)
    async def _value(request: Request, exc: ValueError) -> JSONResponse:
        return problem(422, "Invalid Request", str(exc), request)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem(
            500,
            "Internal Server Error",
            f"{type(exc).__name__}: {exc} (see the server log for the traceback)",
            request,
        )
