"""The LLM interface, its one request path (render -> key -> cache -> generate -> validate -> store) and
the four questions a campaign asks.

Every backend shares `LLM.complete`, so the rule-based stub and a real server render the same template,
hash the same canonical request and validate with the same schema: a campaign cannot tell them apart.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Generic, Literal, TypeVar

from pydantic import BaseModel, TypeAdapter, ValidationError, create_model

import prompts
from service.llm.cache import ResponseCache
from service.llm.errors import LLMCacheError
from service.llm.schemas import ClusterName, Concept, ConceptList, SubstituteChoice

ModelT = TypeVar("ModelT", bound=BaseModel)

SCENARIO_KEYS = ("scene", "season", "weather", "time", "actor")
MAX_REQUESTED_CONCEPTS = 100
MAX_CLUSTER_CONCEPTS = 20


@dataclass(frozen=True)
class ChatRequest:
    """One question, rendered: what a backend answers and what the cache key hashes."""

    task: str
    template_version: int
    variables: Mapping[str, Any]  # the template's inputs, structured (the stub reads these)
    messages: list[dict[str, str]]
    schema: type[BaseModel]

    def canonical(self, model: str) -> dict[str, Any]:
        return {
            "model": model,
            "template": {"name": self.task, "version": self.template_version},
            "messages": self.messages,
            "schema": self.schema.model_json_schema(),
        }


def cache_key(canonical_request: Mapping[str, Any]) -> str:
    """sha256 of the request as canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(canonical_request, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class LLMResult(Generic[ModelT]):
    parsed: ModelT
    raw: str  # the reply text exactly as the model (or the cache) gave it
    cache_key: str
    cached: bool
    latency_s: float  # of this call; a cache hit costs only the lookup
    model: str
    task: str
    template_version: int


def parse_reply(text: str, schema: type[ModelT]) -> ModelT:
    """Validate a reply, tolerating code fences or prose around its one JSON object."""
    start, end = text.find("{"), text.rfind("}")
    if start < 0 or end < start:
        raise ValueError(f"the reply holds no JSON object: {excerpt(text)!r}")
    return schema.model_validate_json(text[start : end + 1])


def describe_error(error: Exception) -> str:
    """One line per failed field (`concepts.2: String should have at most 30 characters`)."""
    if isinstance(error, ValidationError):
        return "; ".join(
            f"{'.'.join(str(part) for part in item['loc']) or '(whole reply)'}: {item['msg']}"
            for item in error.errors()
        )
    return str(error)


def excerpt(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} chars)"


class LLM(ABC):
    """A chat model that answers the campaign's questions with validated JSON."""

    model: str
    cache: ResponseCache | None

    def complete(
        self,
        task: str,
        variables: Mapping[str, Any],
        schema: type[ModelT],
        *,
        template_version: int | None = None,
    ) -> LLMResult[ModelT]:
        if task not in prompts.TASKS:
            raise ValueError(f"task must be one of {list(prompts.TASKS)}, got task={task!r}")
        template = prompts.load(task, template_version)
        request = ChatRequest(task, template.version, dict(variables), template.render(variables), schema)
        canonical = request.canonical(self.model)
        key = cache_key(canonical)
        start = time.monotonic()
        if self.cache is not None and (hit := self.cache.get(key)) is not None:
            try:
                parsed = parse_reply(hit.response, schema)
            except ValueError as error:
                raise LLMCacheError(
                    f"cached {task} answer {key} (model {self.model!r}) no longer validates as "
                    f"{schema.__name__}: {describe_error(error)}; delete that cache entry to ask again"
                ) from error
            return LLMResult(
                parsed, hit.response, key, True, time.monotonic() - start, self.model, task, template.version
            )
        raw, parsed = self._generate(request)
        latency_s = time.monotonic() - start
        if self.cache is not None:
            self.cache.put(
                key, task=task, model=self.model, request=canonical, response=raw, latency_s=latency_s
            )
        return LLMResult(parsed, raw, key, False, latency_s, self.model, task, template.version)

    @abstractmethod
    def _generate(self, request: ChatRequest) -> tuple[str, BaseModel]:
        """Answer `request`: the raw reply text and its validated `request.schema` instance."""


# --- the campaign's questions ---------------------------------------------------------------------


def scenario_variables(scenario: Mapping[str, Any], name: str = "scenario") -> dict[str, str]:
    """The template variables of a scenario dict; keys beyond SCENARIO_KEYS are ignored."""
    if not isinstance(scenario, Mapping):
        raise ValueError(
            f"{name} must be a dict with keys {list(SCENARIO_KEYS)}, got {type(scenario).__name__}"
        )
    missing = [key for key in SCENARIO_KEYS if key not in scenario]
    if missing:
        raise ValueError(f"{name} lacks keys {missing}; it needs {list(SCENARIO_KEYS)}")
    for key in SCENARIO_KEYS:
        value = scenario[key]
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"{name}[{key!r}] must be a non-empty string, got {value!r}")
    return {key: scenario[key].strip() for key in SCENARIO_KEYS}


def source_concepts(llm: LLM, scenario: Mapping[str, Any], n: int = 12) -> LLMResult[ConceptList]:
    """Concepts likely present in the scenario's camera frames (the paper's C^src), at most `n`."""
    _check_count(n, "n", MAX_REQUESTED_CONCEPTS)
    result = llm.complete("source_concepts", {**scenario_variables(scenario), "n": n}, ConceptList)
    return _at_most(result, n)


def target_concepts(
    llm: LLM, scenario: Mapping[str, Any], n: int = 12, purpose: str = "non_drivable"
) -> LLMResult[ConceptList]:
    """Substitute concepts of one kind (the paper's C^tgt), at most `n`; see `prompts.target_purposes()`."""
    _check_count(n, "n", MAX_REQUESTED_CONCEPTS)
    purposes = prompts.target_purposes()
    if purpose not in purposes:
        raise ValueError(f"purpose must be one of {sorted(purposes)}, got purpose={purpose!r}")
    variables = {
        **scenario_variables(scenario),
        "n": n,
        "purpose": purpose,
        "purpose_description": purposes[purpose],
    }
    return _at_most(llm.complete("target_concepts", variables, ConceptList), n)


def substitute(
    llm: LLM, concept: str, context: Mapping[str, Any], candidates: Sequence[str] | None = None
) -> LLMResult[SubstituteChoice]:
    """The paper's h: a plausible substitute for `concept` in the scenario `context`.

    With `candidates` (e.g. the campaign's C^tgt) the answer must be one of them: the schema sent to the
    model then enumerates them, so even a real server cannot answer outside the set.
    """
    concept = _check_concept(concept, "concept")
    variables: dict[str, Any] = {**scenario_variables(context, "context"), "concept": concept}
    if candidates is None:
        variables["candidates"] = "any"
        return llm.complete("substitute", variables, SubstituteChoice)
    if isinstance(candidates, str) or not isinstance(candidates, Sequence) or not candidates:
        raise ValueError(f"candidates must be a non-empty list of concepts or None, got {candidates!r}")
    variables["candidates"] = choices = tuple(
        _check_concept(item, f"candidates[{index}]") for index, item in enumerate(candidates)
    )
    return llm.complete("substitute", variables, _choice_among(choices))


def name_cluster(
    llm: LLM, concepts: Sequence[str], scores: Sequence[float] | None = None
) -> LLMResult[ClusterName]:
    """A short name for a feature cluster from its best-matching concepts (best first) and their scores.

    Scores are rounded to 3 decimals, the precision the prompt shows, so equal prompts mean equal answers.
    """
    if isinstance(concepts, str) or not isinstance(concepts, Sequence):
        raise ValueError(f"concepts must be a list of concepts, best match first, got {concepts!r}")
    _check_count(len(concepts), "len(concepts)", MAX_CLUSTER_CONCEPTS)
    names = [_check_concept(item, f"concepts[{index}]") for index, item in enumerate(concepts)]
    rounded: list[float] | None = None
    if scores is not None:
        if isinstance(scores, str) or not isinstance(scores, Sequence) or len(scores) != len(names):
            raise ValueError(
                f"scores must be a list of {len(names)} numbers (one per concept), got {scores!r}"
            )
        if not all(
            isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s) for s in scores
        ):
            raise ValueError(f"scores must be finite numbers, got {list(scores)!r}")
        rounded = [round(float(s), 3) for s in scores]
    lines = [
        f"{rank}. {name}" + ("" if rounded is None else f" ({rounded[rank - 1]:.3f})")
        for rank, name in enumerate(names, start=1)
    ]
    variables = {"ranked_concepts": "\n".join(lines), "concepts": names, "scores": rounded}
    return llm.complete("name_cluster", variables, ClusterName)


_CONCEPT = TypeAdapter(Concept)


def _check_concept(value: object, name: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {value!r}")
    try:
        return _CONCEPT.validate_python(value)
    except ValidationError as error:
        raise ValueError(f"{name}={value!r} is not a concept: {describe_error(error)}") from None


def _check_count(n: object, name: str, limit: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= limit:
        raise ValueError(f"{name} must be an integer in 1..{limit}, got {n!r}")


def _at_most(result: LLMResult[ConceptList], n: int) -> LLMResult[ConceptList]:
    # Models overshoot "up to n"; the ranking is theirs, so keep the first n.
    concepts = result.parsed.concepts
    if len(concepts) <= n:
        return result
    return dataclasses.replace(result, parsed=result.parsed.model_copy(update={"concepts": concepts[:n]}))


@lru_cache(maxsize=256)
def _choice_among(candidates: tuple[str, ...]) -> type[SubstituteChoice]:
    """SubstituteChoice whose `substitute` must be one of `candidates` (an enum in the JSON schema)."""
    return create_model(
        "SubstituteChoice",
        __base__=SubstituteChoice,
        substitute=(Literal[candidates], ...),  # type: ignore[valid-type]
    )
