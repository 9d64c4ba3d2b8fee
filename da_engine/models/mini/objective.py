"""Training forward and losses of the built-in model.

One pass gives every output the objective needs: layers 1..L-1 run once, then the last layer's
class-token row is evaluated under J key biases at once (the dense extractor's own fast path, see
`da_engine.models._hf_attention.key_biased_layer`): a zero bias (the whole-frame embedding), one
bias per patch (the `masked` dense features exactly as `da_engine.features.dense` computes them at
`layer=L`) and one per object region. Training the product's dense forward directly is what makes
its patch features text-queryable.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from da_engine.features.masks import MaskSpec, key_bias, patch_masks
from da_engine.models import _hf_attention as hf_attn
from da_engine.models.base import run_layer
from da_engine.models.hf import CLIPBackend


@dataclass(frozen=True)
class MaskSetting:
    """One (mask function, strength) the dense loss is trained under."""

    spec: MaskSpec
    r: float


# Settings drawn per step so the features suit the extractor's whole menu, not only one choice.
TRAIN_MASKS: tuple[MaskSetting, ...] = (
    MaskSetting(MaskSpec("exp2"), -10.0),  # the extractor's default
    MaskSetting(MaskSpec("hard", alpha=1.0), -10.0),
    MaskSetting(MaskSpec("hard", alpha=1.5), -20.0),
    MaskSetting(MaskSpec("inv"), -10.0),
    MaskSetting(MaskSpec("exp2"), -5.0),
)


@dataclass(frozen=True)
class TowerOutputs:
    image: torch.Tensor  # (B, D) whole-frame embeddings, unnormalised
    patches: torch.Tensor  # (B, N, D) masked patch features, unnormalised
    regions: torch.Tensor  # (B, R, D) masked region features (R may be 0), unnormalised
    grid: tuple[int, int]
    intermediate: tuple[torch.Tensor, ...]  # (B, N, C) patch tokens after layers 1..L-1 (deep supervision)


def tower_forward(
    model: CLIPBackend,
    pixels: torch.Tensor,
    setting: MaskSetting,
    stride: int | None = None,
    region_masks: torch.Tensor | None = None,
) -> TowerOutputs:
    """Whole-frame, per-patch and per-region outputs of normalised pixels (B, 3, H, W) in one pass.

    region_masks: (B, R, N) soft masks over the patch grid (e.g. `features.masks.region_masks`).
    """
    tokens = model.embed_tokens(pixels, stride)
    *early, last = model.layers
    hidden = tokens.tokens
    intermediate = []
    for layer in early:
        hidden = run_layer(layer, hidden)
        intermediate.append(hidden[:, tokens.num_prefix :])
    batch, num_tokens = hidden.shape[:2]
    patch = patch_masks(tokens.grid, setting.spec).to(hidden.device)
    masks = [patch.unsqueeze(0).expand(batch, -1, -1)]
    if region_masks is not None:
        masks.append(region_masks.to(hidden))
    biases = key_bias(torch.cat(masks, dim=1), setting.r, tokens.num_prefix).to(hidden.dtype)
    unmasked = hidden.new_zeros(batch, 1, num_tokens)
    bias = torch.cat([unmasked, biases], dim=1)  # (B, 1 + N + R, T)
    rows = hf_attn.key_biased_layer(last, hidden, bias, slice(0, 1))  # (B, J, 1, C)
    pooled = model.head(rows.flatten(0, 1)).view(batch, bias.shape[1], -1)
    n = patch.shape[0]
    return TowerOutputs(
        pooled[:, 0], pooled[:, 1 : 1 + n], pooled[:, 1 + n :], tokens.grid, tuple(intermediate)
    )


def image_forward(model: CLIPBackend, pixels: torch.Tensor) -> torch.Tensor:
    """Unnormalised whole-image embeddings (B, D) with gradients (`encode_image` runs in inference mode)."""
    hidden = model.embed_tokens(pixels).tokens
    for layer in model.layers:
        hidden = run_layer(layer, hidden)
    return model.head(hidden)


def soft_cross_entropy(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean over rows of CE against target distributions: logits/target (M, C), weight (M,)."""
    per_row = -(target * logits.log_softmax(dim=-1)).sum(-1)
    return (per_row * weight).sum() / weight.sum().clamp_min(1e-6)


def dense_loss(
    patches: torch.Tensor,
    bank: torch.Tensor,
    target: torch.Tensor,
    scale: torch.Tensor,
    class_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Patch features (B, N, D) vs a class bank (C, D); target (B, N, C) label shares per patch.

    Rows are weighted by their labelled share (unlabelled pixels carry no class) times the mean
    `class_weight` (C,) of their labels, and targets are renormalised over the labelled pixels.
    """
    labelled = target.sum(-1)
    dist = target / labelled.clamp_min(1e-6).unsqueeze(-1)
    weight = labelled if class_weight is None else labelled * (dist @ class_weight.to(dist))
    logits = scale * nn.functional.normalize(patches, dim=-1) @ bank.T
    return soft_cross_entropy(logits.flatten(0, 1), dist.flatten(0, 1), weight.flatten())


def grouped_contrastive(
    images: torch.Tensor, texts: torch.Tensor, groups: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """Symmetric InfoNCE where rows sharing a group id are all positives of each other.

    images/texts (M, D) paired row by row; groups (M,) int (equal ids: same content, e.g. the same
    object kind and colour, so their captions are not negatives of each other).
    """
    logits = scale * nn.functional.normalize(images, dim=-1) @ nn.functional.normalize(texts, dim=-1).T
    positives = (groups[:, None] == groups[None, :]).to(logits.dtype)
    target = positives / positives.sum(-1, keepdim=True)
    ones = torch.ones(len(groups), device=logits.device, dtype=logits.dtype)
    return 0.5 * (soft_cross_entropy(logits, target, ones) + soft_cross_entropy(logits.T, target, ones))


def bank_loss(
    features: torch.Tensor, bank: torch.Tensor, labels: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """Zero-shot classification loss: features (M, D) vs prompt bank (V, D), labels (M,) in [0, V)."""
    logits = scale * nn.functional.normalize(features, dim=-1) @ bank.T
    return nn.functional.cross_entropy(logits, labels)
