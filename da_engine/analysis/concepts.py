"""Concept filtering in the label-free concept-bottleneck style.

An LLM's concept list is noisy: long phrases, near-synonyms, restatements of the scene itself and
concepts that never show up in the data. `filter_concepts` removes them in a fixed order and says
why for each, so the orchestrator can store the provenance. Similarities are cosine similarities
between text embeddings from any encoder (a vision-language model's `encode_text`, or a sentence
model such as all-MiniLM-L6-v2); `count_matches` turns sample frames into the optional match counts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from numbers import Real
from typing import NamedTuple

import torch

from da_engine.latent import ConceptBank, match, validate_threshold

TextEmbedder = Callable[[list[str]], torch.Tensor]


@dataclass(frozen=True)
class ConceptFilterConfig:
    """Removal thresholds; a concept is dropped at ``>=`` the similarity limits, ``>`` the length."""

    max_length: int = 30  # characters, after trimming
    duplicate_similarity: float = 0.9  # to a concept already kept
    class_similarity: float = 0.85  # to any class / scene name
    min_matches: int = 1  # patches best-matched on sample frames (only when counts are given)

    def __post_init__(self) -> None:
        for name in ("max_length", "min_matches"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("duplicate_similarity", "class_similarity"):
            value = getattr(self, name)
            is_number = isinstance(value, Real) and not isinstance(value, bool)
            if not is_number or math.isnan(value) or not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a cosine similarity in [0, 1], got {value!r}")


class Removal(NamedTuple):
    """A dropped concept, a stable reason code and a human-readable detail."""

    concept: str
    reason: str  # "too_long" | "close_to_class" | "never_matched" | "near_duplicate"
    detail: str


@dataclass(frozen=True)
class FilterResult:
    kept: tuple[str, ...]
    removed: tuple[Removal, ...]


def _cosine(embed: TextEmbedder, texts: list[str]) -> torch.Tensor:
    embeddings = embed(texts)
    if not isinstance(embeddings, torch.Tensor) or embeddings.ndim != 2 or embeddings.shape[0] != len(texts):
        raise ValueError(
            f"embed must return a ({len(texts)}, D) tensor, got {getattr(embeddings, 'shape', embeddings)!r}"
        )
    unit = torch.nn.functional.normalize(embeddings.detach().double().cpu(), dim=-1)
    return unit @ unit.T


def filter_concepts(
    concepts: Sequence[str],
    embed: TextEmbedder,
    class_names: Sequence[str] = (),
    match_counts: Mapping[str, int] | None = None,
    config: ConceptFilterConfig = ConceptFilterConfig(),
) -> FilterResult:
    """Keep the usable concepts, in input order; every other one is listed once with its reason.

    Checks run in this order and the first failing one is reported: longer than `max_length`;
    similarity >= `class_similarity` to a class/scene name; fewer than `min_matches` patch matches
    (only when `match_counts` is given; it must cover every concept); similarity >=
    `duplicate_similarity` to an earlier kept concept (so of two synonyms the first listed stays).
    Texts that differ only by case or spacing count as duplicates with similarity 1.
    """
    if isinstance(concepts, str) or not isinstance(concepts, Sequence) or not concepts:
        raise ValueError(f"concepts must be a non-empty list of strings, got {concepts!r}")
    if isinstance(class_names, str) or not isinstance(class_names, Sequence):
        raise ValueError(f"class_names must be a list of strings, got {class_names!r}")
    texts = [*concepts, *class_names]
    bad = [t for t in texts if not isinstance(t, str) or not t.strip()]
    if bad:
        raise ValueError(f"concepts and class_names must be non-blank strings, got {bad!r}")
    if match_counts is not None:
        missing = [c for c in concepts if c not in match_counts]
        if missing:
            raise ValueError(f"match_counts must give a count for every concept; missing {missing!r}")

    sim = _cosine(embed, [" ".join(t.split()) for t in texts])
    n = len(concepts)
    kept: list[int] = []
    kept_texts: dict[str, int] = {}

    def why_removed(i: int, concept: str) -> Removal | None:
        trimmed = " ".join(concept.split())
        if len(trimmed) > config.max_length:
            return Removal(concept, "too_long", f"{len(trimmed)} characters > {config.max_length}")
        if class_names:
            closest = int(sim[i, n:].argmax())
            if sim[i, n + closest] >= config.class_similarity:
                return Removal(
                    concept,
                    "close_to_class",
                    f"similarity {float(sim[i, n + closest]):.3f} >= {config.class_similarity} "
                    f"to class {class_names[closest]!r}",
                )
        if match_counts is not None and match_counts[concept] < config.min_matches:
            return Removal(
                concept, "never_matched", f"{match_counts[concept]} matched patches < {config.min_matches}"
            )
        if trimmed.casefold() in kept_texts:
            return Removal(
                concept, "near_duplicate", f"same text as {concepts[kept_texts[trimmed.casefold()]]!r}"
            )
        if kept:
            nearest = max(kept, key=lambda k: float(sim[i, k]))
            if sim[i, nearest] >= config.duplicate_similarity:
                return Removal(
                    concept,
                    "near_duplicate",
                    f"similarity {float(sim[i, nearest]):.3f} >= {config.duplicate_similarity} "
                    f"to {concepts[nearest]!r}",
                )
        return None

    removed: list[Removal] = []
    for i, concept in enumerate(concepts):
        removal = why_removed(i, concept)
        if removal is None:
            kept.append(i)
            kept_texts[" ".join(concept.split()).casefold()] = i
        else:
            removed.append(removal)
    return FilterResult(tuple(concepts[i] for i in kept), tuple(removed))


def count_matches(
    features: torch.Tensor, bank: ConceptBank, threshold: float | None = None
) -> dict[str, int]:
    """How many patches of `features` (..., D) each concept best-matches with similarity >= threshold."""
    limit = validate_threshold(threshold)
    found = match(features, bank)
    counted = found.index.reshape(-1)[found.similarity.reshape(-1) >= limit]
    counts = torch.bincount(counted, minlength=len(bank)).tolist()
    return dict(zip(bank.texts, counts, strict=True))
