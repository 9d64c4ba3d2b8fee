"""Prompt templates, concept validation and the text-embedding cache shared by every backend."""

from __future__ import annotations

from collections.abc import Sequence

import torch

# One template is the default: cheap, and what the latent-simulation code matches against unless a
# campaign asks for an ensemble.
DEFAULT_TEMPLATES: tuple[str, ...] = ("a photo of a {}.",)

# A driving-flavoured ensemble in the style of CLIP's zero-shot prompt sets (generic photo phrasings
# plus road-scene contexts); pass it as `templates=ENSEMBLE_TEMPLATES`.
ENSEMBLE_TEMPLATES: tuple[str, ...] = (
    "a photo of a {}.",
    "a photo of the {}.",
    "a blurry photo of a {}.",
    "a dark photo of a {}.",
    "a photo of a {} on the road.",
    "a dashcam photo of a {}.",
    "a {} seen from a car.",
)


def validate_templates(templates: Sequence[str]) -> tuple[str, ...]:
    """Templates must be a non-empty sequence of distinct strings with exactly one `{}` slot each."""
    if isinstance(templates, str) or not isinstance(templates, Sequence) or len(templates) == 0:
        raise ValueError(
            f"templates: expected a non-empty list of strings with one '{{}}' each, got {templates!r}"
        )
    for template in templates:
        if not isinstance(template, str) or template.count("{}") != 1:
            raise ValueError(f"templates: each template needs exactly one '{{}}' slot, got {template!r}")
    if len(set(templates)) != len(templates):
        raise ValueError(f"templates: duplicate templates in {list(templates)!r}; accepted: distinct strings")
    return tuple(templates)


def validate_concepts(texts: Sequence[str]) -> list[str]:
    """Concepts must be a non-empty list of distinct, non-blank strings."""
    if isinstance(texts, str) or not isinstance(texts, Sequence) or len(texts) == 0:
        raise ValueError(f"texts: expected a non-empty list of concept strings, got {texts!r}")
    for text in texts:
        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"texts: every concept must be a non-blank string, got {text!r}")
    seen: set[str] = set()
    duplicates = sorted({text for text in texts if text in seen or seen.add(text)})
    if duplicates:
        raise ValueError(f"texts: duplicate concepts {duplicates!r}; accepted: distinct strings")
    return list(texts)


class TextEmbeddingCache:
    """Normalised per-prompt embeddings keyed by (model_id, template, concept), with hit counters."""

    def __init__(self) -> None:
        self._store: dict[tuple[str, str, str], torch.Tensor] = {}
        self.hits = 0
        self.misses = 0

    def contains(self, model_id: str, template: str, concept: str) -> bool:
        found = (model_id, template, concept) in self._store
        if found:
            self.hits += 1
        else:
            self.misses += 1
        return found

    def put(self, model_id: str, template: str, concept: str, embedding: torch.Tensor) -> None:
        self._store[(model_id, template, concept)] = embedding

    def get(self, model_id: str, template: str, concept: str) -> torch.Tensor:
        return self._store[(model_id, template, concept)]

    def clear(self) -> None:
        self._store.clear()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._store)
