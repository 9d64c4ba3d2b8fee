"""The one place that knows the insides of HF encoder layers and of SigLIP's pooling attention.

`CLIPEncoderLayer` and `SiglipEncoderLayer` share a structure (pre-norm `layer_norm1`, `self_attn`
with `q_proj`/`k_proj`/`v_proj`/`out_proj`, residual, `layer_norm2`, `mlp`, residual), and SigLIP's
pooling head is a `torch.nn.MultiheadAttention` with a packed input projection. The dense extractor's
fast paths take these modules apart here, so neither backend nor the feature code re-derives them.

Every bias in this module is a *key* bias: one additive value per key token, shared by every query
row, which is exactly the paper's `(1 - M) r` with `M = [m, ..., m]^T`.
"""

from __future__ import annotations

import torch
from torch import nn


def split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(P, T, C) -> (P, heads, T, C / heads)."""
    batch, tokens, width = x.shape
    return x.view(batch, tokens, num_heads, width // num_heads).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(..., heads, T, head_dim) -> (..., T, heads * head_dim)."""
    *lead, heads, tokens, head_dim = x.shape
    return x.transpose(-3, -2).reshape(*lead, tokens, heads * head_dim)


def layer_projections(
    layer: nn.Module, hidden: torch.Tensor, query_rows: slice | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pre-norm + q/k/v projections of one encoder layer, split into heads: (P, heads, T, head_dim).

    `query_rows` restricts the queries to those token rows (e.g. the class token), keys and values
    always cover every token.
    """
    attn = layer.self_attn
    normed = layer.layer_norm1(hidden)
    queries = normed if query_rows is None else normed[:, query_rows]
    return (
        split_heads(attn.q_proj(queries), attn.num_heads),
        split_heads(attn.k_proj(normed), attn.num_heads),
        split_heads(attn.v_proj(normed), attn.num_heads),
    )


def layer_finish(layer: nn.Module, residual: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
    """Output projection, residual and MLP block of an encoder layer; `attended` is (..., heads, T, hd)."""
    hidden = residual + layer.self_attn.out_proj(merge_heads(attended))
    return hidden + layer.mlp(layer.layer_norm2(hidden))


def shared_kv_attention(logits: torch.Tensor, values: torch.Tensor, key_bias: torch.Tensor) -> torch.Tensor:
    """J biased softmaxes over one image's scaled logits: the QK^T product is computed once, not J times.

    logits (B, heads, Q, T) already scaled, values (B, heads, T, hd), key_bias (B, J, T)
    -> (B, J, heads, Q, hd).
    """
    batch, heads, num_queries, num_keys = logits.shape
    num_biases = key_bias.shape[1]
    weights = torch.softmax(logits.unsqueeze(1) + key_bias[:, :, None, None, :], dim=-1)
    # Stack the J biased weight rows per head so one (J * Q, T) @ (T, hd) product per head suffices
    # (a broadcast matmul against values.unsqueeze(1) would copy V J times first).
    stacked = weights.transpose(1, 2).reshape(batch, heads, num_biases * num_queries, num_keys)
    attended = (stacked @ values).view(batch, heads, num_biases, num_queries, -1)
    return attended.transpose(1, 2)


def key_biased_layer(
    layer: nn.Module, hidden: torch.Tensor, key_bias: torch.Tensor, query_rows: slice | None = None
) -> torch.Tensor:
    """One encoder layer run J times on each of B sequences, once per key bias: (B, J, T', C).

    hidden (B, T, C) and key_bias (B, J, T): the bias is added to every query row's logits (the
    paper's M has identical rows), so Q, K, V and Q K^T are computed once per sequence and only the
    softmax and what follows it are per bias. `query_rows` computes only those output rows (T' of
    them), e.g. the class token after the last layer. Pass J = 1 for one bias per sequence.
    """
    queries, keys, values = layer_projections(layer, hidden, query_rows)
    logits = (queries @ keys.transpose(-1, -2)) * layer.self_attn.scale
    attended = shared_kv_attention(logits, values, key_bias)  # (B, J, heads, T', hd)
    residual = hidden if query_rows is None else hidden[:, query_rows]
    return layer_finish(layer, residual.unsqueeze(1), attended)


# ------------------------------------------------------------------ SigLIP attention-pooling head
def mha_projections(mha: nn.MultiheadAttention) -> tuple[torch.Tensor, ...]:
    """(W_q, W_k, W_v, b_q, b_k, b_v) of a packed-projection `nn.MultiheadAttention`."""
    if not mha._qkv_same_embed_dim or mha.in_proj_bias is None or not mha.batch_first:
        raise ValueError(
            "pooling head: expected a batch_first nn.MultiheadAttention with packed in_proj weight and bias"
        )
    return (*mha.in_proj_weight.chunk(3), *mha.in_proj_bias.chunk(3))


def mha_value_path(mha: nn.MultiheadAttention, tokens: torch.Tensor) -> torch.Tensor:
    """What each token alone contributes through the attention: out_proj(W_v x + b_v), (B, T, C)."""
    _, _, w_v, _, _, b_v = mha_projections(mha)
    return mha.out_proj(nn.functional.linear(tokens, w_v, b_v))


def mha_probe_rows(
    mha: nn.MultiheadAttention, probe: torch.Tensor, tokens: torch.Tensor, key_bias: torch.Tensor
) -> torch.Tensor:
    """A single learned probe attending over (B, T, C) tokens under J key biases (B, J, T): (B, J, C)."""
    w_q, w_k, w_v, b_q, b_k, b_v = mha_projections(mha)
    heads = mha.num_heads
    batch = tokens.shape[0]
    query = split_heads(nn.functional.linear(probe.reshape(1, 1, -1), w_q, b_q), heads)
    keys = split_heads(nn.functional.linear(tokens, w_k, b_k), heads)
    values = split_heads(nn.functional.linear(tokens, w_v, b_v), heads)
    logits = (query.expand(batch, -1, -1, -1) @ keys.transpose(-1, -2)) * mha.head_dim**-0.5
    attended = shared_kv_attention(logits, values, key_bias)  # (B, J, heads, 1, hd)
    return mha.out_proj(merge_heads(attended)[:, :, 0])


def pool_head_finish(pool_head: nn.Module, attended: torch.Tensor) -> torch.Tensor:
    """The pooling head after its attention: residual + MLP(LayerNorm(x)), as in SigLIP."""
    return attended + pool_head.mlp(pool_head.layernorm(attended))


# ------------------------------------------------------------ one-pass dense baselines (last block)
def value_path(layer: nn.Module, hidden: torch.Tensor) -> torch.Tensor:
    """MaskCLIP's last block: out_proj(v_proj(LN1(x))), no attention mixing, residual or MLP."""
    attn = layer.self_attn
    return attn.out_proj(attn.v_proj(layer.layer_norm1(hidden)))


def key_key_attention(layer: nn.Module, hidden: torch.Tensor, logit_bias: torch.Tensor) -> torch.Tensor:
    """NACLIP's last block: softmax(K K^T * scale + bias) V through out_proj, no residual or MLP."""
    _, keys, values = layer_projections(layer, hidden, query_rows=slice(0, 0))
    logits = (keys @ keys.transpose(-1, -2)) * layer.self_attn.scale + logit_bias
    return layer.self_attn.out_proj(merge_heads(torch.softmax(logits, dim=-1) @ values))


def facet(layer: nn.Module, hidden: torch.Tensor, name: str) -> torch.Tensor:
    """The query, key or value tokens (B, T, C) a layer computes from its input (I-ViT features)."""
    attn = layer.self_attn
    projection = {"query": attn.q_proj, "key": attn.k_proj, "value": attn.v_proj}[name]
    return projection(layer.layer_norm1(hidden))
