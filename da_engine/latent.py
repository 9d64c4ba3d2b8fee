"""Language-augmented latent-space simulation (paper section "Language-augmented Latent Space Simulation").

Patch features F' live in the same space as text features T_k, so a scene can be edited without
rendering: (1) embed concept texts once into a `ConceptBank`, (2) find each patch's best-matching
source concept by dot-product similarity (`match`), (3) replace the patch by the text feature of a
substitute chosen by h -- an explicit source -> targets prior, a uniformly random target, or a
callable rule -- when its similarity clears a threshold and a Bernoulli(prob) draw says so (`swap`).
`cross_modal` is the special case "replace a patch by its own best-matching text feature" behind the
paper's Table II sweep, and the paper's debugging experiment ("describe the scene only by these
concepts") is `cross_modal` on a subset bank with no threshold.

Threshold semantics, shared by every function here: a patch is replaceable when its best similarity
is ``>= threshold``. ``None`` means no threshold (every patch is replaceable, even one whose best
similarity is negative); ``inf`` replaces nothing; finite thresholds must be ``>= 0``. Similarity is
the plain dot product (cosine for the L2-normalised features the extractor produces), so
``threshold=0`` is *not* the same as ``None``: it keeps the patches that are anti-aligned with every
concept. CLIP-like image-text cosines are small (about 0.1 to 0.35), hence the paper's sweep values.

Everything is batched over any leading dims ``(..., D)`` with no Python loop over patches. Randomness
comes from exactly two uniforms per patch (Bernoulli, substitute choice), drawn on the generator's
device (CPU when no generator is given) and then moved to the features' device: a seed gives the
same draws whatever device the features live on, and with the built-in mappings a batch of frames
gives the same result as the frames one after another through the same CPU generator.

The transforms (`SwapTransform`, `CrossModalTransform`, `SubsetTransform`) are what the evaluator
and the policy trainer apply every step: ``transform(features, generator)`` returns the edited
features, ``transform.apply(...)`` the full `LatentResult`. They pickle (jobs ship them to worker
processes; a swap transform keeps its random stream position) and round-trip through a JSON-able
config (`to_config` / `transform_from_config`), since campaign jobs are stored as JSON.
"""

from __future__ import annotations

import base64
import json
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from numbers import Real
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np
import torch

RANDOM_TARGET = "random"


class TextEncoder(Protocol):
    """The slice of `da_engine.models.base.VisionLanguageModel` a bank needs."""

    model_id: str

    def encode_text(self, texts: list[str], templates: list[str] | None = None) -> torch.Tensor: ...


def _validate_texts(texts: Sequence[str], name: str) -> tuple[str, ...]:
    if isinstance(texts, str) or not isinstance(texts, Sequence):
        raise ValueError(f"{name} must be a non-empty list of concept strings, got {type(texts).__name__}")
    texts = tuple(texts)
    if not texts:
        raise ValueError(f"{name} must be a non-empty list of concept strings, got an empty list")
    bad = [t for t in texts if not isinstance(t, str) or not t.strip()]
    if bad:
        raise ValueError(f"{name} must contain non-blank strings only, got {bad!r}")
    # Case and surrounding blanks do not change what a concept means, so "Car" duplicates "car ".
    seen: dict[str, str] = {}
    duplicates = []
    for text in texts:
        key = " ".join(text.split()).casefold()
        if key in seen:
            duplicates.append((seen[key], text))
        seen.setdefault(key, text)
    if duplicates:
        raise ValueError(f"{name} must not contain duplicate concepts, got {duplicates!r}")
    return texts


@dataclass(frozen=True, eq=False)
class ConceptBank:
    """Concept texts and their (K, D) L2-normalised text embeddings from one model and template.

    Banks are canonically kept on the CPU in float32 (they travel in pickles and configs); `to()`
    makes a device copy for the hot path.
    """

    texts: tuple[str, ...]
    embeddings: torch.Tensor
    model_id: str
    template: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "texts", _validate_texts(self.texts, "texts"))
        emb = self.embeddings
        if not isinstance(emb, torch.Tensor) or emb.ndim != 2 or not emb.is_floating_point():
            raise ValueError(
                "embeddings must be a floating (K, D) tensor with one row per concept, got "
                f"{getattr(emb, 'shape', type(emb).__name__)}"
            )
        if emb.shape[0] != len(self.texts):
            raise ValueError(f"embeddings has {emb.shape[0]} rows but texts has {len(self.texts)} concepts")
        if emb.shape[1] == 0:
            raise ValueError("embeddings must have D >= 1 columns, got 0")
        if not bool(torch.isfinite(emb).all()):
            raise ValueError("embeddings must be finite, got NaN or inf entries")
        tolerance = 1e-3 if emb.dtype in (torch.float32, torch.float64) else 1e-2
        norm_error = (emb.double().norm(dim=-1) - 1).abs().max().item()
        if norm_error > tolerance:
            raise ValueError(f"embeddings rows must be L2-normalised, got a norm off by {norm_error:.3g}")
        if not isinstance(self.model_id, str) or not self.model_id:
            raise ValueError(f"model_id must be a non-empty string, got {self.model_id!r}")
        if self.template is not None and (not isinstance(self.template, str) or not self.template.strip()):
            raise ValueError(f"template must be None or a non-blank string, got {self.template!r}")

    @classmethod
    def from_model(cls, model: TextEncoder, texts: Sequence[str], template: str | None = None) -> ConceptBank:
        """Embed `texts` with `model.encode_text` (which caches by model, template and text)."""
        texts = _validate_texts(texts, "texts")
        templates = None if template is None else [template]
        with torch.no_grad():
            embeddings = model.encode_text(list(texts), templates=templates)
        return cls(texts, embeddings.detach().to("cpu", torch.float32), model.model_id, template)

    def __len__(self) -> int:
        return len(self.texts)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ConceptBank):
            return NotImplemented
        return (
            self.texts == other.texts
            and self.model_id == other.model_id
            and self.template == other.template
            and self.embeddings.shape == other.embeddings.shape
            and torch.equal(self.embeddings.cpu(), other.embeddings.cpu().to(self.embeddings.dtype))
        )

    __hash__ = None  # type: ignore[assignment]  # mutable tensor inside: banks are not dict keys

    @property
    def dim(self) -> int:
        return self.embeddings.shape[1]

    def indices(self, texts: Sequence[str]) -> list[int]:
        """Row index of each text; unknown texts raise ValueError listing the bank's concepts."""
        position = {text: i for i, text in enumerate(self.texts)}
        unknown = [t for t in texts if t not in position]
        if unknown:
            raise ValueError(f"concepts {unknown!r} are not in the bank; accepted: {list(self.texts)!r}")
        return [position[t] for t in texts]

    def subset(self, texts: Sequence[str]) -> ConceptBank:
        """A bank with only `texts`, in the order given."""
        texts = _validate_texts(texts, "texts")
        return ConceptBank(texts, self.embeddings[self.indices(texts)], self.model_id, self.template)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> ConceptBank:
        """A copy with embeddings on `device`/`dtype` (self when nothing changes)."""
        embeddings = self.embeddings.to(device=device, dtype=dtype)
        if embeddings is self.embeddings:
            return self
        # The rows were validated already; re-checking would sync the device on every step.
        bank = object.__new__(ConceptBank)
        for name, value in (
            ("texts", self.texts),
            ("embeddings", embeddings),
            ("model_id", self.model_id),
            ("template", self.template),
        ):
            object.__setattr__(bank, name, value)
        return bank

    def to_config(self, include_embeddings: bool = True) -> dict[str, Any]:
        """JSON-able description; without embeddings, `from_config` re-encodes with a model."""
        config: dict[str, Any] = {
            "texts": list(self.texts),
            "model_id": self.model_id,
            "template": self.template,
        }
        if include_embeddings:
            raw = self.embeddings.detach().to("cpu", torch.float32).contiguous().numpy().astype("<f4")
            config["embeddings"] = {
                "dtype": "float32",
                "shape": list(raw.shape),
                "base64": base64.b64encode(raw.tobytes()).decode("ascii"),
            }
        return config

    @classmethod
    def from_config(cls, config: Mapping[str, Any], model: TextEncoder | None = None) -> ConceptBank:
        """Inverse of `to_config`; a config without embeddings needs the `model` it names."""
        if not isinstance(config, Mapping) or "texts" not in config or "model_id" not in config:
            raise ValueError("config must be a mapping with 'texts' and 'model_id' (ConceptBank.to_config)")
        texts, model_id, template = config["texts"], config["model_id"], config.get("template")
        if model is not None and model.model_id != model_id:
            raise ValueError(f"model has model_id {model.model_id!r} but the bank config needs {model_id!r}")
        encoded = config.get("embeddings")
        if encoded is None:
            if model is None:
                raise ValueError("model is required: the bank config carries no embeddings to decode")
            return cls.from_model(model, texts, template)
        if encoded.get("dtype") != "float32" or len(encoded.get("shape", ())) != 2:
            raise ValueError("config['embeddings'] must have dtype 'float32' and a 2-D shape")
        raw = np.frombuffer(base64.b64decode(encoded["base64"]), dtype="<f4")
        rows, cols = encoded["shape"]
        if raw.size != rows * cols:
            raise ValueError(
                f"config['embeddings'] holds {raw.size} values, shape {encoded['shape']} needs {rows * cols}"
            )
        return cls(texts, torch.from_numpy(raw.reshape(rows, cols).astype(np.float32)), model_id, template)


class Match(NamedTuple):
    """Best-matching concept per patch: `index` (...,) long and its `similarity` (...,)."""

    index: torch.Tensor
    similarity: torch.Tensor


def _check_features(features: torch.Tensor, bank: ConceptBank) -> None:
    if not isinstance(features, torch.Tensor) or features.ndim == 0 or not features.is_floating_point():
        raise ValueError(
            "features must be a floating tensor of shape (..., D), got "
            f"{getattr(features, 'shape', type(features).__name__)}"
        )
    if features.shape[-1] != bank.dim:
        raise ValueError(f"features has D={features.shape[-1]} but the concept bank has D={bank.dim}")


def similarity(features: torch.Tensor, bank: ConceptBank) -> torch.Tensor:
    """(..., K) dot-product similarity of every patch to every concept of `bank`."""
    _check_features(features, bank)
    return features @ bank.to(features.device, features.dtype).embeddings.T


def match(features: torch.Tensor, bank: ConceptBank) -> Match:
    """Per-patch argmax over the bank's concepts (paper eq. for T_{F'(j)}); ties go to the lower index."""
    best_similarity, best_index = similarity(features, bank).max(dim=-1)
    return Match(best_index, best_similarity)


def validate_threshold(threshold: float | None) -> float:
    """Check a threshold (module doc) and return it as a float for ``similarity >= it`` (None -> -inf)."""
    if threshold is None:
        return -math.inf
    is_number = isinstance(threshold, Real) and not isinstance(threshold, bool)
    if not is_number or math.isnan(threshold) or threshold < 0:
        raise ValueError(
            "threshold must be None (replace regardless of similarity), a number >= 0, or inf "
            f"(replace nothing), got {threshold!r}"
        )
    return float(threshold)


def _validate_prob(prob: float) -> float:
    if isinstance(prob, bool) or not isinstance(prob, Real) or not 0.0 <= prob <= 1.0:
        raise ValueError(
            f"prob must be a number in [0, 1] (chance to replace an eligible patch), got {prob!r}"
        )
    return float(prob)


def _check_compatible(source: ConceptBank, target: ConceptBank) -> None:
    if source.model_id != target.model_id or source.dim != target.dim:
        raise ValueError(
            "source_bank and target_bank must come from the same model and dimension, got "
            f"{source.model_id!r} (D={source.dim}) and {target.model_id!r} (D={target.dim})"
        )


@dataclass(frozen=True, eq=False)
class SwapStats:
    """Per source concept counts over every patch of a call (or a sum of calls, via ``+``).

    matched: patches whose best source match is the concept; eligible: of those, the ones above the
    threshold with a substitute; replaced: of those, the ones the Bernoulli(prob) draw replaced;
    replaced_into[s, t]: replaced patches of source s that became target t.
    """

    source_texts: tuple[str, ...]
    target_texts: tuple[str, ...]
    patches: int
    matched: torch.Tensor  # (K_src,) long
    eligible: torch.Tensor  # (K_src,) long
    replaced: torch.Tensor  # (K_src,) long
    replaced_into: torch.Tensor  # (K_src, K_tgt) long

    def __add__(self, other: SwapStats) -> SwapStats:
        if (self.source_texts, self.target_texts) != (other.source_texts, other.target_texts):
            raise ValueError("other must count the same source and target concepts to be added")
        return SwapStats(
            self.source_texts,
            self.target_texts,
            self.patches + other.patches,
            self.matched + other.matched.to(self.matched.device),
            self.eligible + other.eligible.to(self.eligible.device),
            self.replaced + other.replaced.to(self.replaced.device),
            self.replaced_into + other.replaced_into.to(self.replaced_into.device),
        )

    @property
    def replaced_fraction(self) -> float:
        return int(self.replaced.sum()) / self.patches if self.patches else 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-able counts; `into` lists only the targets that received patches."""
        matched, eligible, replaced = self.matched.tolist(), self.eligible.tolist(), self.replaced.tolist()
        into = self.replaced_into.tolist()
        return {
            "patches": self.patches,
            "replaced_fraction": self.replaced_fraction,
            "concepts": {
                source: {
                    "matched": matched[s],
                    "eligible": eligible[s],
                    "replaced": replaced[s],
                    "into": {target: into[s][t] for t, target in enumerate(self.target_texts) if into[s][t]},
                }
                for s, source in enumerate(self.source_texts)
            },
        }


class LatentResult(NamedTuple):
    """Edited features (same shape and dtype), the (...,) boolean replaced mask and the counts."""

    features: torch.Tensor
    replaced: torch.Tensor
    stats: SwapStats


def _replace(
    features: torch.Tensor,
    found: Match,
    target_index: torch.Tensor,
    eligible: torch.Tensor,
    replaced: torch.Tensor,
    source: ConceptBank,
    target: ConceptBank,
) -> LatentResult:
    """Write target text features where `replaced`, and count per concept; no host sync."""
    safe_target = target_index.clamp(min=0)  # -1 means "keep"; those patches are never in `replaced`
    substitutes = target.embeddings[safe_target]
    edited = torch.where(replaced.unsqueeze(-1), substitutes, features)

    k_src, k_tgt = len(source), len(target)
    best = found.index.reshape(-1)

    def per_source(mask: torch.Tensor) -> torch.Tensor:
        counts = torch.zeros(k_src, dtype=torch.long, device=features.device)
        return counts.scatter_add_(0, best, mask.reshape(-1).long())

    pair = best * k_tgt + safe_target.reshape(-1)
    into = torch.zeros(k_src * k_tgt, dtype=torch.long, device=features.device)
    into.scatter_add_(0, pair, replaced.reshape(-1).long())
    stats = SwapStats(
        source.texts,
        target.texts,
        best.numel(),
        per_source(torch.ones_like(replaced)),
        per_source(eligible),
        per_source(replaced),
        into.view(k_src, k_tgt),
    )
    return LatentResult(edited, replaced, stats)


def cross_modal(features: torch.Tensor, bank: ConceptBank, threshold: float | None) -> LatentResult:
    """Replace each patch by its best-matching text feature where similarity >= threshold.

    ``threshold=None`` replaces every patch (pure text features, the paper's "null"); ``inf``
    replaces none (pure image features). Deterministic: no randomness involved.
    """
    limit = validate_threshold(threshold)
    _check_features(features, bank)
    bank = bank.to(features.device, features.dtype)
    found = match(features, bank)
    replaced = found.similarity >= limit
    return _replace(features, found, found.index, replaced, replaced, bank, bank)


class SubstitutionRule(Protocol):
    """A callable h: per patch, the target index to substitute, or -1 to keep the patch.

    Called with the features (..., D), the source `Match`, both banks already on the features'
    device and dtype, and the generator (None: the default RNG; it may live on another device than
    the features, so draw on ``generator.device`` and move). Returns a long tensor shaped like
    ``match.index``. Register it with `register_rule` to give it a name usable in configs.
    """

    def __call__(
        self,
        features: torch.Tensor,
        match: Match,
        source: ConceptBank,
        target: ConceptBank,
        generator: torch.Generator | None,
    ) -> torch.Tensor: ...


_RULES: dict[str, SubstitutionRule] = {}


def register_rule(name: str) -> Callable[[SubstitutionRule], SubstitutionRule]:
    """Decorator: make a substitution rule addressable by `name` in swap mappings and configs.

    Configs and pickles store only the name, so the module that registers a custom rule must be
    imported wherever such a transform is rebuilt (a worker process, for instance).
    """
    if not isinstance(name, str) or not name or name == RANDOM_TARGET:
        raise ValueError(f"name must be a non-empty string other than {RANDOM_TARGET!r}, got {name!r}")

    def decorate(rule: SubstitutionRule) -> SubstitutionRule:
        if name in _RULES and _RULES[name] is not rule:
            raise ValueError(f"name {name!r} is already registered to {_RULES[name]!r}")
        _RULES[name] = rule
        return rule

    return decorate


def rule_names() -> list[str]:
    return sorted(_RULES)


@register_rule("nearest_to_concept")
def nearest_to_concept(
    features: torch.Tensor,
    match: Match,
    source: ConceptBank,
    target: ConceptBank,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """The target whose text is closest to the matched source concept's text (car -> truck, not tree)."""
    closest = (source.embeddings @ target.embeddings.T).argmax(dim=-1)
    return closest[match.index]


@register_rule("nearest_to_patch")
def nearest_to_patch(
    features: torch.Tensor,
    match: Match,
    source: ConceptBank,
    target: ConceptBank,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """The target closest to the patch itself: a context-aware h that keeps what the patch looks like."""
    return (features @ target.embeddings.T).argmax(dim=-1)


MappingSpec = str | Mapping[str, str | Sequence[str] | Mapping[str, float]] | SubstitutionRule


def _normalise_mapping(
    mapping: MappingSpec, source: ConceptBank, target: ConceptBank
) -> str | dict[str, dict[str, float]] | SubstitutionRule:
    """Canonical form: "random", a rule name, {source: {target: weight}}, or an unregistered callable."""
    accepted = (
        f"{RANDOM_TARGET!r}, a registered rule name {rule_names()!r}, a dict source -> target(s) "
        "(a target, a list of targets, or {target: weight}), or a SubstitutionRule callable"
    )
    if isinstance(mapping, str):
        if mapping == RANDOM_TARGET or mapping in _RULES:
            return mapping
        raise ValueError(f"mapping must be {accepted}, got {mapping!r}")
    if isinstance(mapping, Mapping):
        if not mapping:
            raise ValueError("mapping must map at least one source concept, got an empty dict")
        source.indices(list(mapping))
        normalised: dict[str, dict[str, float]] = {}
        for src, targets in mapping.items():
            if isinstance(targets, str):
                targets = [targets]
            if isinstance(targets, Mapping):
                weights = dict(targets)
            else:
                targets = list(targets)
                if len(set(targets)) != len(targets):
                    raise ValueError(f"mapping[{src!r}] lists a target twice: {targets!r}")
                weights = dict.fromkeys(targets, 1.0)
            if not weights:
                raise ValueError(f"mapping[{src!r}] must name at least one target")
            target.indices(list(weights))
            bad = {
                t: w
                for t, w in weights.items()
                if isinstance(w, bool) or not isinstance(w, Real) or not math.isfinite(w) or w <= 0
            }
            if bad:
                raise ValueError(f"mapping[{src!r}] weights must be finite numbers > 0, got {bad!r}")
            normalised[src] = {t: float(w) for t, w in weights.items()}
        return normalised
    if callable(mapping):
        registered = [name for name, rule in _RULES.items() if rule is mapping]
        return registered[0] if registered else mapping
    raise ValueError(f"mapping must be {accepted}, got {type(mapping).__name__}")


def _compile_mapping(
    mapping: str | dict[str, dict[str, float]] | SubstitutionRule, source: ConceptBank, target: ConceptBank
) -> torch.Tensor | SubstitutionRule:
    """A normalised mapping as the rule to call, or a (K_src, K_tgt) float64 prior over substitutes
    where an all-zero row means "never replace this source"."""
    if callable(mapping):
        return mapping
    if isinstance(mapping, str) and mapping != RANDOM_TARGET:
        return _RULES[mapping]
    if mapping == RANDOM_TARGET:
        return torch.ones(len(source), len(target), dtype=torch.float64)
    weights = torch.zeros(len(source), len(target), dtype=torch.float64)
    for src, targets in mapping.items():
        (row,) = source.indices([src])
        weights[row, target.indices(list(targets))] = torch.tensor(
            list(targets.values()), dtype=torch.float64
        )
    return weights


def _sample_targets(weights: torch.Tensor, best: torch.Tensor, uniform: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF draw of a target per patch from its source row; -1 where the row is empty."""
    cdf = weights.cumsum(dim=-1)[best]  # (..., K_tgt)
    total = cdf[..., -1]
    # float32 uniforms in [0, 1) scaled in float64 stay strictly below `total`, so the index is < K_tgt,
    # and right=True skips zero-weight targets.
    point = (uniform.double() * total).unsqueeze(-1)
    drawn = torch.searchsorted(cdf.contiguous(), point, right=True).squeeze(-1)
    return torch.where(total > 0, drawn, torch.full_like(drawn, -1))


def _draw_uniforms(
    shape: torch.Size, generator: torch.Generator | None, device: torch.device
) -> torch.Tensor:
    """Two uniforms per patch (Bernoulli, target choice) on the generator's device, then moved."""
    draw_device = generator.device if generator is not None else torch.device("cpu")
    return torch.rand((*shape, 2), generator=generator, device=draw_device, dtype=torch.float32).to(device)


def _check_rule_output(chosen: object, shape: torch.Size, k_tgt: int) -> torch.Tensor:
    if not isinstance(chosen, torch.Tensor) or chosen.shape != shape or chosen.dtype != torch.long:
        raise ValueError(
            f"mapping rule must return a long tensor of shape {tuple(shape)}, got "
            f"{getattr(chosen, 'dtype', type(chosen).__name__)} {tuple(getattr(chosen, 'shape', ()))}"
        )
    if chosen.numel() and (int(chosen.min()) < -1 or int(chosen.max()) >= k_tgt):
        raise ValueError(f"mapping rule must return target indices in [-1, {k_tgt - 1}]")
    return chosen


def _swap(
    features: torch.Tensor,
    source: ConceptBank,
    target: ConceptBank,
    mapping: torch.Tensor | SubstitutionRule,
    threshold: float,
    prob: float,
    generator: torch.Generator | None,
) -> LatentResult:
    """`swap` after validation: banks on device, mapping as a weights matrix or a rule."""
    found = match(features, source)
    uniform = _draw_uniforms(found.index.shape, generator, features.device)
    if isinstance(mapping, torch.Tensor):
        target_index = _sample_targets(mapping, found.index, uniform[..., 1])
    else:
        chosen = mapping(features, found, source, target, generator)
        target_index = _check_rule_output(chosen, found.index.shape, len(target))
    eligible = (found.similarity >= threshold) & (target_index >= 0)
    replaced = eligible & (uniform[..., 0] < prob)  # u in [0, 1): prob=1 always, prob=0 never
    return _replace(features, found, target_index, eligible, replaced, source, target)


def swap(
    features: torch.Tensor,
    source_bank: ConceptBank,
    target_bank: ConceptBank,
    mapping: MappingSpec = RANDOM_TARGET,
    threshold: float | None = None,
    prob: float = 1.0,
    generator: torch.Generator | None = None,
) -> LatentResult:
    """Swap patches matching source concepts for text features of target concepts.

    A patch is *eligible* when its best source match has similarity >= `threshold` (see the module
    doc for None / inf / 0) and the mapping offers a substitute for that source; each eligible patch
    is replaced with probability `prob`. `mapping` chooses the substitute (the paper's h):

    - ``"random"``: a uniformly random target, independently per patch;
    - ``{source: targets}``: a target, a list (uniform among them) or ``{target: weight}`` (a prior);
      sources left out are never replaced, so a bank can hold "absorbing" concepts like road or sky;
    - a registered rule name (`rule_names()`) or a `SubstitutionRule` callable.
    """
    threshold_value = validate_threshold(threshold)
    prob_value = _validate_prob(prob)
    _check_compatible(source_bank, target_bank)
    _check_features(features, source_bank)
    normalised = _normalise_mapping(mapping, source_bank, target_bank)
    source = source_bank.to(features.device, features.dtype)
    target = target_bank.to(features.device, features.dtype)
    compiled = _compile_mapping(normalised, source_bank, target_bank)
    if isinstance(compiled, torch.Tensor):
        compiled = compiled.to(features.device)
    return _swap(features, source, target, compiled, threshold_value, prob_value, generator)


def _threshold_to_config(threshold: float | None) -> float | str | None:
    # JSON has no infinity; "inf" keeps configs strict JSON.
    return "inf" if threshold is not None and math.isinf(threshold) else threshold


def _threshold_from_config(value: float | str | None) -> float | None:
    return math.inf if value == "inf" else value


class LatentTransform(ABC):
    """A feature-batch edit applied every step by the evaluator and the policy trainer.

    Calling it returns the edited features (what the policy consumes); `apply` also returns the
    replaced mask and the per-concept counts.
    """

    kind: ClassVar[str]

    @abstractmethod
    def apply(self, features: torch.Tensor, generator: torch.Generator | None = None) -> LatentResult:
        """Edit a (..., D) batch; `generator` overrides the transform's own random stream."""

    def __call__(self, features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return self.apply(features, generator).features

    @abstractmethod
    def to_config(self, include_embeddings: bool = True) -> dict[str, Any]:
        """JSON-able config with a "kind" key; `transform_from_config` rebuilds the transform."""

    @classmethod
    @abstractmethod
    def from_config(cls, config: Mapping[str, Any], model: TextEncoder | None = None) -> LatentTransform:
        """Inverse of `to_config` (`model` re-encodes banks stored without embeddings)."""


class _DeviceCache:
    """Per (device, dtype) copies of the banks, so a GPU loop does not re-upload them each step."""

    def __init__(self) -> None:
        self.entries: dict[tuple[torch.device, torch.dtype], tuple[Any, ...]] = {}

    def get(self, features: torch.Tensor, build: Callable[[], tuple[Any, ...]]) -> tuple[Any, ...]:
        key = (features.device, features.dtype)
        if key not in self.entries:
            self.entries[key] = build()
        return self.entries[key]


class SwapTransform(LatentTransform):
    """`swap` with fixed banks, mapping, threshold and prob, and its own seeded random stream.

    Each call advances the stream (two uniforms per patch), so successive steps get fresh draws;
    `reset()` rewinds to `seed`. A pickled copy continues from the same stream position; a config
    round trip restarts at `seed`.
    """

    kind = "swap"

    def __init__(
        self,
        source_bank: ConceptBank,
        target_bank: ConceptBank,
        mapping: MappingSpec = RANDOM_TARGET,
        threshold: float | None = None,
        prob: float = 1.0,
        seed: int = 0,
    ) -> None:
        self._limit = validate_threshold(threshold)
        _validate_prob(prob)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        _check_compatible(source_bank, target_bank)
        self.source_bank, self.target_bank = source_bank, target_bank
        self.mapping = _normalise_mapping(mapping, source_bank, target_bank)
        self.threshold, self.prob, self.seed = threshold, float(prob), seed
        self._compiled = _compile_mapping(self.mapping, source_bank, target_bank)
        self._cache = _DeviceCache()
        self.reset()

    def reset(self) -> None:
        self.generator = torch.Generator().manual_seed(self.seed)

    def _compiled_for(self, features: torch.Tensor) -> tuple[Any, ...]:
        def build() -> tuple[Any, ...]:
            source = self.source_bank.to(features.device, features.dtype)
            target = self.target_bank.to(features.device, features.dtype)
            compiled = self._compiled
            if isinstance(compiled, torch.Tensor):
                compiled = compiled.to(features.device)
            return source, target, compiled

        return self._cache.get(features, build)

    def apply(self, features: torch.Tensor, generator: torch.Generator | None = None) -> LatentResult:
        _check_features(features, self.source_bank)
        source, target, compiled = self._compiled_for(features)
        stream = self.generator if generator is None else generator
        return _swap(features, source, target, compiled, self._limit, self.prob, stream)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = _DeviceCache()  # device copies stay behind; workers rebuild their own
        return state

    def to_config(self, include_embeddings: bool = True) -> dict[str, Any]:
        if callable(self.mapping):
            raise ValueError(
                "mapping is an unregistered callable and has no JSON form; register it with "
                "register_rule(name) or pass an explicit dict"
            )
        return {
            "kind": self.kind,
            "source_bank": self.source_bank.to_config(include_embeddings),
            "target_bank": self.target_bank.to_config(include_embeddings),
            "mapping": self.mapping,
            "threshold": _threshold_to_config(self.threshold),
            "prob": self.prob,
            "seed": self.seed,
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any], model: TextEncoder | None = None) -> SwapTransform:
        _check_kind(config, cls.kind)
        return cls(
            ConceptBank.from_config(config["source_bank"], model),
            ConceptBank.from_config(config["target_bank"], model),
            config["mapping"],
            _threshold_from_config(config.get("threshold")),
            config.get("prob", 1.0),
            config.get("seed", 0),
        )


class CrossModalTransform(LatentTransform):
    """`cross_modal` with a fixed bank and threshold (deterministic; the generator is unused)."""

    kind = "cross_modal"

    def __init__(self, bank: ConceptBank, threshold: float | None) -> None:
        validate_threshold(threshold)
        self.bank, self.threshold = bank, threshold
        self._cache = _DeviceCache()

    def apply(self, features: torch.Tensor, generator: torch.Generator | None = None) -> LatentResult:
        _check_features(features, self.bank)
        (bank,) = self._cache.get(features, lambda: (self.bank.to(features.device, features.dtype),))
        return cross_modal(features, bank, self.threshold)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = _DeviceCache()
        return state

    def to_config(self, include_embeddings: bool = True) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "bank": self.bank.to_config(include_embeddings),
            "threshold": _threshold_to_config(self.threshold),
        }

    @classmethod
    def from_config(cls, config: Mapping[str, Any], model: TextEncoder | None = None) -> CrossModalTransform:
        _check_kind(config, cls.kind)
        if "threshold" not in config:
            raise ValueError("config must give 'threshold' (null replaces every patch, 'inf' none)")
        bank = ConceptBank.from_config(config["bank"], model)
        return cls(bank, _threshold_from_config(config["threshold"]))


class SubsetTransform(CrossModalTransform):
    """Describe the scene only by `concepts`: every patch becomes its best match among them.

    The paper's debugging experiment: cross_modal on the subset bank with no threshold.
    """

    kind = "subset"

    def __init__(self, bank: ConceptBank, concepts: Sequence[str] | None = None) -> None:
        super().__init__(bank if concepts is None else bank.subset(concepts), threshold=None)

    @property
    def concepts(self) -> tuple[str, ...]:
        return self.bank.texts

    def to_config(self, include_embeddings: bool = True) -> dict[str, Any]:
        return {"kind": self.kind, "bank": self.bank.to_config(include_embeddings)}

    @classmethod
    def from_config(cls, config: Mapping[str, Any], model: TextEncoder | None = None) -> SubsetTransform:
        _check_kind(config, cls.kind)
        return cls(ConceptBank.from_config(config["bank"], model))


TRANSFORMS: dict[str, type[LatentTransform]] = {
    cls.kind: cls for cls in (SwapTransform, CrossModalTransform, SubsetTransform)
}


def _check_kind(config: Mapping[str, Any], kind: str) -> None:
    if not isinstance(config, Mapping) or config.get("kind") != kind:
        found = config.get("kind") if isinstance(config, Mapping) else type(config).__name__
        raise ValueError(f"config['kind'] must be {kind!r}, got {found!r}")


def transform_from_config(config: Mapping[str, Any], model: TextEncoder | None = None) -> LatentTransform:
    """Rebuild any transform from its `to_config()` output, dispatching on "kind"."""
    kind = config.get("kind") if isinstance(config, Mapping) else None
    if kind not in TRANSFORMS:
        raise ValueError(f"config['kind'] must be one of {sorted(TRANSFORMS)!r}, got {kind!r}")
    return TRANSFORMS[kind].from_config(config, model)


def transform_from_spec(
    spec: str, model: TextEncoder | None = None, option: str = "transform"
) -> tuple[LatentTransform, dict[str, Any]]:
    """A transform and its config from inline JSON (starts with "{") or a JSON file's path, as
    command-line options take them; ``option`` names the option in errors."""
    if spec.lstrip().startswith("{"):
        text = spec  # inline: never tested as a path (a long JSON string is no valid file name)
    elif Path(spec).is_file():
        text = Path(spec).read_text()
    else:
        raise ValueError(f"{option}: {spec!r} is neither inline JSON nor a file (a latent transform config)")
    try:
        config = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(
            f"{option} must be a JSON file or inline JSON of a latent transform config: {error}"
        ) from error
    return transform_from_config(config, model), config
