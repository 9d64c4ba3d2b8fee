"""The naive, obviously-correct `masked` extractor: one full forward per target through the real modules.

For every image and target j it builds the paper's full matrix M^(j) = [m^(j), ..., m^(j)]^T, passes
the bias (1 - M^(j)) r as the `attention_mask` of each real HF encoder layer from `layer` on (the
module's own attention adds it to its scaled logits), and, with `pool_mask`, as the `attn_mask` of
the pooling head's `nn.MultiheadAttention`. It exists to check the batched path in `dense.py` and
to measure what that path saves; it is slow by design.
"""

from __future__ import annotations

import numpy as np
import torch

from da_engine.features.dense import DenseFeatures, MaskSpec, plan_masked
from da_engine.models.base import VisionLanguageModel, run_layer


@torch.inference_mode()
def dense_reference(
    model: VisionLanguageModel,
    images: torch.Tensor | np.ndarray,
    layer: int | None = None,
    mask: MaskSpec | str | None = None,
    r: float | None = None,
    stride: int | None = None,
    regions: torch.Tensor | np.ndarray | None = None,
    pool_mask: bool = False,
    size: tuple[int, int] | None = None,
) -> DenseFeatures:
    """`dense(model, images, "masked", ...)` computed target by target (same arguments, same result)."""
    plan = plan_masked(model, images, layer, mask, r, stride, regions, pool_mask, size)
    batch, num_targets, num_tokens = plan.bias.shape
    pooled = plan.hidden.new_empty(batch, num_targets, model.embed_dim)
    for image in range(batch):
        for target in range(num_targets):
            key_row = plan.bias[image, target]  # (T,)
            full_bias = key_row.expand(num_tokens, num_tokens)[None, None]  # every query row: same mask
            hidden = plan.hidden[image : image + 1]
            for index, encoder_layer in enumerate(model.layers, start=1):
                hidden = run_layer(encoder_layer, hidden, full_bias if index >= plan.layer else None)
            pool_bias = key_row[None] if plan.pool_mask else None
            pooled[image, target] = model.head(hidden, pool_bias=pool_bias)[0]
    features = plan.shape_features(pooled)
    return DenseFeatures(features, True, "masked", plan.grid, plan.stride, plan.layer)
