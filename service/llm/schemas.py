"""Response models every LLM answer is validated against (the same for the real client and the stub).

Validation errors are pydantic `ValidationError`s (a `ValueError`) whose locations name the field, e.g.
`concepts.2: String should have at most 30 characters`.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, StringConstraints, field_validator

MAX_CONCEPT_CHARS = 30  # longer "concepts" are sentences; label-free CBM practice drops them
MAX_CLUSTER_NAME_CHARS = 40

Concept = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=MAX_CONCEPT_CHARS)]
ClusterLabel = Annotated[
    str, StringConstraints(strip_whitespace=True, min_length=1, max_length=MAX_CLUSTER_NAME_CHARS)
]


class ConceptList(BaseModel):
    """Concepts in natural language, most relevant first."""

    concepts: list[Concept]
    rationale: str | None = None

    @field_validator("concepts")
    @classmethod
    def _drop_repeats(cls, concepts: list[str]) -> list[str]:
        # LLMs often repeat a concept in another case; the first mention keeps its rank.
        seen: set[str] = set()
        unique = []
        for concept in concepts:
            if concept.casefold() not in seen:
                seen.add(concept.casefold())
                unique.append(concept)
        if not unique:
            raise ValueError("concepts must hold at least one concept")
        return unique


class SubstituteChoice(BaseModel):
    """The paper's function h: what may plausibly replace `concept` in this context."""

    concept: Concept
    substitute: Concept
    rationale: str | None = None


class ClusterName(BaseModel):
    """A short human name for a cluster of patch features, from its best-matching concepts."""

    name: ClusterLabel
    rationale: str | None = None


# Keywords that OpenAI's strict structured-output mode rejects; pydantic still enforces them locally.
_UNSUPPORTED_STRICT_KEYS = frozenset({"minLength", "maxLength", "minItems", "maxItems", "pattern", "default"})


def strict_json_schema(schema: type[BaseModel]) -> dict[str, Any]:
    """`schema`'s JSON schema in the subset `response_format: json_schema, strict: true` accepts.

    Strict mode wants every property required (optional ones are nullable instead) and no extra keys.
    """
    return _strictify(schema.model_json_schema())


def _strictify(node: Any) -> Any:
    """A rebuilt copy of `node` (the input is never modified)."""
    if isinstance(node, list):
        return [_strictify(item) for item in node]
    if not isinstance(node, dict):
        return node
    out = {}
    for key, value in node.items():
        if key in ("properties", "$defs"):  # keys below these are names, not keywords
            out[key] = {name: _strictify(sub) for name, sub in value.items()}
        elif key not in _UNSUPPORTED_STRICT_KEYS:
            out[key] = _strictify(value)
    if out.get("type") == "object" and "properties" in out:
        out["required"] = list(out["properties"])
        out["additionalProperties"] = False
    return out
