"""GET /metrics: Prometheus text format, open like /v1/health (counts and latencies, no research data)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import DbDep
from service.observability import CONTENT_TYPE, render_metrics

router = APIRouter(tags=["health"])


@router.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE: {}}}})
def metrics(db: DbDep) -> Response:
    return Response(render_metrics(db), media_type=CONTENT_TYPE)
