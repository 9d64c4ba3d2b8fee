"""Response cache: every validated LLM answer is stored under its request hash, because regenerating
an answer is not reproducible even at temperature 0. The service keeps it in the `llm_calls` table;
`InMemoryCache` serves tests and notebooks."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Protocol


@dataclass(frozen=True)
class CachedResponse:
    key: str
    task: str
    model: str
    request: dict[str, Any]  # the canonical request the key hashes: model, template, messages, schema
    response: str  # the raw reply text, exactly as the model wrote it
    latency_s: float  # of the original call


class ResponseCache(Protocol):
    def get(self, key: str) -> CachedResponse | None: ...

    def put(
        self, key: str, *, task: str, model: str, request: dict[str, Any], response: str, latency_s: float
    ) -> None:
        """Store one answer. Two workers may race on a key; keeping either answer is correct."""
        ...


class InMemoryCache:
    """A thread-safe dict; the first answer stored under a key wins, as a unique DB column would."""

    def __init__(self) -> None:
        self._entries: dict[str, CachedResponse] = {}
        self._lock = threading.Lock()

    def get(self, key: str) -> CachedResponse | None:
        with self._lock:
            return self._entries.get(key)

    def put(
        self, key: str, *, task: str, model: str, request: dict[str, Any], response: str, latency_s: float
    ) -> None:
        entry = CachedResponse(key, task, model, request, response, latency_s)
        with self._lock:
            self._entries.setdefault(key, entry)

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)
