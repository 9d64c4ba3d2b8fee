"""LLM layer: an OpenAI-compatible chat client and the rule-based stub behind one interface.

llm = build_llm()                                   # offline stub (the default)
llm = build_llm(base_url="http://127.0.0.1:8000/v1", model="qwen2.5-7b-instruct", cache=my_cache)
concepts = source_concepts(llm, {"scene": "rural", "season": "summer", "weather": "dry",
                                 "time": "day", "actor": "car"}, n=12).parsed.concepts
"""

from __future__ import annotations

import httpx

from service.llm.base import (
    LLM,
    SCENARIO_KEYS,
    ChatRequest,
    LLMResult,
    cache_key,
    name_cluster,
    source_concepts,
    substitute,
    target_concepts,
)
from service.llm.cache import CachedResponse, InMemoryCache, ResponseCache
from service.llm.errors import (
    LLMCacheError,
    LLMDeadlineError,
    LLMError,
    LLMHTTPError,
    LLMResponseError,
    LLMUnavailableError,
)
from service.llm.openai_chat import OpenAIChatLLM
from service.llm.schemas import ClusterName, ConceptList, SubstituteChoice
from service.llm.stub import RuleBasedLLM


def build_llm(
    base_url: str | None = None,
    model: str | None = None,
    api_key: str | None = None,
    *,
    cache: ResponseCache | None = None,
    timeout_s: float = 30.0,
    deadline_s: float = 120.0,
    max_retries: int = 3,
    http_client: httpx.Client | None = None,
) -> LLM:
    """The rule-based stub when `base_url` is None (as `DA_LLM_BASE_URL` unset), else an OpenAI client."""
    if base_url is None:
        return RuleBasedLLM(cache=cache)
    if model is None:
        raise ValueError("model is required with base_url (the server's model name, e.g. DA_LLM_MODEL)")
    return OpenAIChatLLM(
        base_url,
        model,
        api_key,
        timeout_s=timeout_s,
        deadline_s=deadline_s,
        max_retries=max_retries,
        cache=cache,
        http_client=http_client,
    )


__all__ = [
    "LLM",
    "SCENARIO_KEYS",
    "CachedResponse",
    "ChatRequest",
    "ClusterName",
    "ConceptList",
    "InMemoryCache",
    "LLMCacheError",
    "LLMDeadlineError",
    "LLMError",
    "LLMHTTPError",
    "LLMResponseError",
    "LLMResult",
    "LLMUnavailableError",
    "OpenAIChatLLM",
    "ResponseCache",
    "RuleBasedLLM",
    "SubstituteChoice",
    "build_llm",
    "cache_key",
    "name_cluster",
    "source_concepts",
    "substitute",
    "target_concepts",
]
