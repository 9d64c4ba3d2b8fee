"""The LLM response cache on the `llm_calls` table, and the LLM the settings ask for.

Every validated answer is stored under its request hash with the prompt, reply, model and latency,
so a campaign's concept sets can be traced to the exact exchange and re-planning is reproducible.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.dialects import postgresql, sqlite

from service.db.models import LLMCall
from service.db.session import Database
from service.llm import LLM, CachedResponse
from service.llm import build_llm as build_llm_client
from service.observability import LLM_CACHE_LOOKUPS, LLM_REQUEST_SECONDS, LLM_REQUESTS
from service.settings import Settings


class DBResponseCache:
    """`service.llm.ResponseCache` backed by `llm_calls`; the first answer stored under a key wins."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def get(self, key: str) -> CachedResponse | None:
        with self.db.read_session() as session:
            row = session.scalar(select(LLMCall).where(LLMCall.cache_key == key))
        LLM_CACHE_LOOKUPS.labels("miss" if row is None else "hit").inc()
        if row is None:
            return None
        return CachedResponse(row.cache_key, row.task, row.model, row.request, row.response, row.latency_s)

    def put(
        self, key: str, *, task: str, model: str, request: dict[str, Any], response: str, latency_s: float
    ) -> None:
        dialect = postgresql if self.db.dialect == "postgresql" else sqlite
        stmt = dialect.insert(LLMCall).values(
            cache_key=key, task=task, model=model, request=request, response=response, latency_s=latency_s
        )
        with self.db.session() as session:
            session.execute(stmt.on_conflict_do_nothing(index_elements=["cache_key"]))
            session.commit()
        # Every answer fetched upstream passes through here once, so this is where requests are counted.
        LLM_REQUESTS.labels(task, model).inc()
        LLM_REQUEST_SECONDS.labels(task).observe(latency_s)


def build_llm(settings: Settings, db: Database) -> LLM:
    return build_llm_client(
        settings.llm_base_url,
        settings.llm_model,
        settings.llm_api_key,
        cache=DBResponseCache(db),
        timeout_s=settings.llm_timeout_s,
        deadline_s=settings.llm_deadline_s,
        max_retries=settings.llm_max_retries,
    )
