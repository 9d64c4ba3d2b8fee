"""`dense(...)`: patch- or region-aligned features in one call, the paper's method and baselines.

Methods (all return `DenseFeatures`):

- `masked` (the paper): target j's key mask biases attention from layer `layer` to the end; the
  pooled head output is the feature of j. Patch targets give (B, H', W', D), `regions` (B, R, D).
  Text-aligned and L2-normalised.
- `tokens`: each final token through the head alone (raw projected patch tokens).
- `maskclip`: the last block's value path (no attention mixing, residual or MLP), then the head.
- `naclip`: last block with key-key attention plus a Gaussian neighbourhood bias, no residual/MLP.
- `ivit`: the query/key/value tokens of layer `layer` (not text-aligned; raw, unnormalised).

Cost of `masked`: for a class-token readout masked only at the last layer, only the class-token
query row of that layer is needed, so all N targets share one forward through layers 1..L-1 and the
last layer's K/V: about one plain forward in total. Masking from an earlier layer needs every token
of every target through layers l..L: exact, and processed in blocks of at most `max_batch` (image,
target) sequences so memory stays bounded. For SigLIP, `pool_mask=True` also masks the pooling
head's probe; with `layer = L + 1` it masks only the head, which is SigLIP's one-pass analogue.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from da_engine.features.masks import MaskSpec, key_bias, patch_masks, region_masks, validate_strength
from da_engine.models import _hf_attention as hf_attn
from da_engine.models.base import VisionLanguageModel, run_layer

Method = Literal["masked", "tokens", "maskclip", "naclip", "ivit"]
METHODS: tuple[str, ...] = ("masked", "tokens", "maskclip", "naclip", "ivit")
FACETS: tuple[str, ...] = ("query", "key", "value")
DEFAULT_MASK = MaskSpec()
DEFAULT_R = -10.0
DEFAULT_NACLIP_SIGMA = 5.0  # NACLIP's Gaussian width, in patch-grid cells


@dataclass(frozen=True)
class DenseFeatures:
    """Features and how they were made."""

    features: torch.Tensor  # (B, H', W', D) per patch, or (B, R, D) per region; float32
    text_aligned: bool  # in the joint image-text space (and L2-normalised)
    method: str
    grid: tuple[int, int]  # (H', W') patch grid of the frame
    stride: int
    layer: int  # first masked layer (masked), facet layer (ivit), L for last-block methods


@dataclass(frozen=True)
class MaskedPlan:
    """Everything `masked` needs, validated once and shared with the naive reference."""

    hidden: torch.Tensor  # (B, T, C) tokens entering layer 1
    bias: torch.Tensor  # (B, J, T) key bias per target, in the model's dtype
    grid: tuple[int, int]
    stride: int
    layer: int  # 1-based first masked encoder layer; L + 1 = none (SigLIP head-only)
    pool_mask: bool
    regions: bool

    def shape_features(self, features: torch.Tensor) -> torch.Tensor:
        """(B, J, D) pooled vectors -> normalised float32 (B, H', W', D) or (B, R, D)."""
        features = nn.functional.normalize(features.float(), dim=-1)
        return features if self.regions else features.reshape(features.shape[0], *self.grid, -1)


@torch.inference_mode()
def dense(
    model: VisionLanguageModel,
    images: torch.Tensor | np.ndarray,
    method: Method = "masked",
    layer: int | None = None,
    mask: MaskSpec | str | None = None,
    r: float | None = None,
    stride: int | None = None,
    regions: torch.Tensor | np.ndarray | None = None,
    pool_mask: bool = False,
    facet: str | None = None,
    naclip_sigma: float | None = None,
    max_batch: int = 32,
    size: tuple[int, int] | None = None,
) -> DenseFeatures:
    """Dense features of `images` (see the module docstring for the methods).

    layer: 1-based; `masked` masks layers `layer..L` (default L), `ivit` reads layer `layer`'s facet.
    mask / r: `masked` only; MaskSpec (or its kind) and the strength r < 0 (defaults exp2, -10). r is in
        units of the attention logits after the 1/sqrt(head_dim) scaling, where HF adds masks.
    stride: patch stride, a divisor of the patch size (default: the patch size; smaller overlaps).
    regions: `masked` only; boolean (R, H, W) or (B, R, H, W) masks over the frames.
    pool_mask: `masked` with an attention-pool readout (SigLIP) only; also mask the pooling probe.
    facet: `ivit` only; "query", "key" or "value" (default "key").
    naclip_sigma: `naclip` only; Gaussian width in grid cells (default 5).
    max_batch: at most this many (image, target) sequences per block in deep masked passes.
    size: optional (H, W) to resize frames to before everything else (never a crop).
    """
    if method not in METHODS:
        raise ValueError(f"method: unknown {method!r}; accepted: {list(METHODS)}")
    if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
        raise ValueError(f"max_batch: expected an int >= 1, got {max_batch!r}")
    _reject_unused(
        method,
        mask=(mask, "masked"),
        r=(r, "masked"),
        regions=(regions, "masked"),
        pool_mask=(pool_mask or None, "masked"),
        facet=(facet, "ivit"),
        naclip_sigma=(naclip_sigma, "naclip"),
    )
    if method == "masked":
        plan = plan_masked(model, images, layer, mask, r, stride, regions, pool_mask, size)
        features = plan.shape_features(_masked_batched(model, plan, max_batch))
        return DenseFeatures(features, True, method, plan.grid, plan.stride, plan.layer)

    tokens = model.embed_tokens(model.preprocess(images, size), stride)
    depth = len(model.layers)
    if method == "ivit":
        layer = _validate_layer(layer, depth, allow_head_only=False)
        hidden = _run_plain(model.layers[: layer - 1], tokens.tokens)
        values = hf_attn.facet(model.layers[layer - 1], hidden, _validate_facet(facet))
        patches = values[:, tokens.num_prefix :].float()
        return DenseFeatures(_to_grid(patches, tokens.grid), False, method, tokens.grid, tokens.stride, layer)

    if layer is not None and layer != depth:
        raise ValueError(f"layer: {method!r} works on the last block only; accepted: None or {depth}")
    *early, last = model.layers
    hidden = _run_plain(early, tokens.tokens)
    if method == "tokens":
        final = run_layer(last, hidden)
    elif method == "maskclip":
        final = hf_attn.value_path(last, hidden)
    else:
        sigma = _validate_sigma(naclip_sigma)
        prior = _gaussian_bias(tokens.grid, sigma, tokens.num_prefix).to(hidden.device, hidden.dtype)
        final = hf_attn.key_key_attention(last, hidden, prior)
    projected = model.project_tokens(final)[:, tokens.num_prefix :]
    features = nn.functional.normalize(projected.float(), dim=-1)
    return DenseFeatures(_to_grid(features, tokens.grid), True, method, tokens.grid, tokens.stride, depth)


def plan_masked(
    model: VisionLanguageModel,
    images: torch.Tensor | np.ndarray,
    layer: int | None,
    mask: MaskSpec | str | None,
    r: float | None,
    stride: int | None,
    regions: torch.Tensor | np.ndarray | None,
    pool_mask: bool,
    size: tuple[int, int] | None,
) -> MaskedPlan:
    """Validate the `masked` arguments and build the tokens and per-target key biases."""
    if not isinstance(pool_mask, bool):
        raise ValueError(f"pool_mask: expected a bool, got {pool_mask!r}")
    if pool_mask and model.readout != "attention_pool":
        raise ValueError(
            f"pool_mask: {model.model_id!r} has a {model.readout} readout; "
            "accepted only for attention_pool readouts (SigLIP)"
        )
    spec = _validate_mask(mask)
    strength = DEFAULT_R if r is None else validate_strength(r)
    depth = len(model.layers)
    first = _validate_layer(layer, depth, allow_head_only=pool_mask)
    pixels = model.preprocess(images, size)  # validates the frames first
    frame = _frame_size(images)
    tokens = model.embed_tokens(pixels, stride)
    batch = pixels.shape[0]
    if regions is None:
        masks = patch_masks(tokens.grid, spec).unsqueeze(0).expand(batch, -1, -1)
    else:
        if mask is not None:
            raise ValueError("mask: regions carry their own masks; pass mask=None together with regions")
        masks = region_masks(
            regions, batch, frame, tuple(pixels.shape[-2:]), tokens.patch_size, tokens.stride
        )
    bias = key_bias(masks, strength, tokens.num_prefix).to(device=pixels.device, dtype=tokens.tokens.dtype)
    return MaskedPlan(
        hidden=tokens.tokens,
        bias=bias,
        grid=tokens.grid,
        stride=tokens.stride,
        layer=first,
        pool_mask=pool_mask,
        regions=regions is not None,
    )


def _masked_batched(model: VisionLanguageModel, plan: MaskedPlan, max_batch: int) -> torch.Tensor:
    """(B, J, D) pooled vectors for every target, exactly as the per-target reference computes them."""
    layers = model.layers
    depth = len(layers)
    hidden = _run_plain(layers[: plan.layer - 1], plan.hidden)
    batch, num_targets, num_tokens = plan.bias.shape
    out = torch.empty(batch, num_targets, model.embed_dim, dtype=hidden.dtype, device=hidden.device)
    class_rows = slice(0, 1)

    if plan.layer > depth:  # SigLIP head only: every target shares the whole encoder pass
        for images, targets in _blocks(batch, num_targets, max_batch * num_tokens):
            out[images, targets] = model.head_many(hidden[images], plan.bias[images, targets])
        return out

    if plan.layer == depth and model.readout == "class_token":
        # Only the class-token query row of the last layer reaches the head; it is cheap per target.
        for images, targets in _blocks(batch, num_targets, max_batch * num_tokens):
            rows = hf_attn.key_biased_layer(
                layers[-1], hidden[images], plan.bias[images, targets], class_rows
            )
            out[images, targets] = model.head(rows.flatten(0, 1)).view(rows.shape[0], rows.shape[1], -1)
        return out

    for images, targets in _blocks(batch, num_targets, max_batch):
        bias = plan.bias[images, targets]  # (b, j, T)
        b, j = bias.shape[:2]
        # Layer l's input is shared by all targets of an image: its Q, K, V and Q K^T are computed once.
        state = hf_attn.key_biased_layer(layers[plan.layer - 1], hidden[images], bias)
        state = state.flatten(0, 1)  # (b * j, T, C): one sequence per (image, target)
        flat_bias = bias.reshape(b * j, 1, num_tokens)
        for index in range(plan.layer, depth):
            rows = class_rows if model.readout == "class_token" and index == depth - 1 else None
            state = hf_attn.key_biased_layer(layers[index], state, flat_bias, rows)[:, 0]
        pooled = model.head_many(state, flat_bias)[:, 0] if plan.pool_mask else model.head(state)
        out[images, targets] = pooled.view(b, j, -1)
    return out


def _blocks(batch: int, num_targets: int, budget: int) -> Iterator[tuple[slice, slice]]:
    """(image, target) blocks of at most `budget` pairs: whole images when they fit, else target chunks."""
    if num_targets <= budget:
        per_block = budget // num_targets
        for start in range(0, batch, per_block):
            yield slice(start, min(start + per_block, batch)), slice(0, num_targets)
        return
    for image in range(batch):
        for start in range(0, num_targets, budget):
            yield slice(image, image + 1), slice(start, min(start + budget, num_targets))


def _run_plain(layers: list[torch.nn.Module], hidden: torch.Tensor) -> torch.Tensor:
    for layer in layers:
        hidden = run_layer(layer, hidden)
    return hidden


def _to_grid(patches: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    return patches.reshape(patches.shape[0], *grid, patches.shape[-1])


def _gaussian_bias(grid: tuple[int, int], sigma: float, num_prefix: int) -> torch.Tensor:
    """NACLIP's neighbourhood prior exp(-d^2 / 2 sigma^2) between patches; prefix rows/columns get 0."""
    rows, cols = torch.meshgrid(torch.arange(grid[0]), torch.arange(grid[1]), indexing="ij")
    cells = torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=-1).float()
    prior = torch.exp(-torch.cdist(cells, cells).square() / (2 * sigma**2))
    return nn.functional.pad(prior, (num_prefix, 0, num_prefix, 0), value=0.0)


def _validate_layer(layer: int | None, depth: int, allow_head_only: bool) -> int:
    top = depth + 1 if allow_head_only else depth
    if layer is None:
        return depth
    if isinstance(layer, bool) or not isinstance(layer, int) or not 1 <= layer <= top:
        extra = f" ({top} = pooling head only, with pool_mask=True)" if allow_head_only else ""
        raise ValueError(
            f"layer: expected an int in [1, {top}]{extra} (1-based, {depth} layers), got {layer!r}"
        )
    return layer


def _validate_mask(mask: MaskSpec | str | None) -> MaskSpec:
    if mask is None:
        return DEFAULT_MASK
    if isinstance(mask, str):
        return MaskSpec(kind=mask)  # type: ignore[arg-type]
    if not isinstance(mask, MaskSpec):
        raise ValueError(f"mask: expected a MaskSpec or one of 'hard', 'exp2', 'inv', got {mask!r}")
    return mask


def _validate_facet(facet: str | None) -> str:
    if facet is None:
        return "key"
    if facet not in FACETS:
        raise ValueError(f"facet: unknown {facet!r}; accepted: {list(FACETS)}")
    return facet


def _validate_sigma(sigma: float | None) -> float:
    if sigma is None:
        return DEFAULT_NACLIP_SIGMA
    if (
        isinstance(sigma, bool)
        or not isinstance(sigma, int | float)
        or not sigma > 0
        or sigma == float("inf")
    ):
        raise ValueError(f"naclip_sigma: expected a finite number > 0 (grid cells), got {sigma!r}")
    return float(sigma)


def _frame_size(images: torch.Tensor | np.ndarray) -> tuple[int, int]:
    """(H, W) of the caller's frames, whatever their layout (preprocess validates the rest)."""
    shape = tuple(images.shape)
    uint8 = images.dtype == (np.uint8 if isinstance(images, np.ndarray) else torch.uint8)
    return (shape[1], shape[2]) if uint8 else (shape[-2], shape[-1])


def _reject_unused(method: str, **arguments: tuple[object, str]) -> None:
    """Arguments a method does not use must stay unset, so nothing is silently ignored."""
    for name, (value, owner) in arguments.items():
        if value is not None and method != owner:
            raise ValueError(
                f"{name}: only method={owner!r} uses it; got {name}={value!r} with method={method!r}"
            )
