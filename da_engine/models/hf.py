"""HF `transformers` CLIP and SigLIP behind `VisionLanguageModel`.

The backends hold the real HF modules (embeddings, encoder layers, norms, heads) and only add what
the paper's pipeline needs on top: whole-frame preprocessing, patch embedding with any stride that
divides the patch size, bicubic positional-embedding interpolation to any (H', W') grid, and a text
encoder slot. `CLIPBackend` takes any text encoder module, which is how the built-in `mini` model
reuses the CLIP image path with its own text tower.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn
from transformers import CLIPModel, PreTrainedModel, PreTrainedTokenizerBase, SiglipModel

from da_engine.models import _hf_attention as hf_attn
from da_engine.models.base import Family, Readout, TokenGrid, VisionLanguageModel
from da_engine.models.text import DEFAULT_TEMPLATES

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)


class HFTextEncoder(nn.Module):
    """Tokenizer + HF text tower (+ optional projection): finished prompts -> (N, D).

    CLIP pools at the end-of-text token and needs the padding mask; SigLIP was trained on prompts
    padded to the full context and pools the last position, so it pads to `max_length` and gets no
    mask (the usage HF documents for SigLIP).
    """

    def __init__(
        self,
        text_model: nn.Module,
        tokenizer: PreTrainedTokenizerBase,
        projection: nn.Module | None,
        embed_dim: int,
        pad_to_max_length: bool,
    ) -> None:
        super().__init__()
        self.text_model = text_model
        self.projection = projection
        self.tokenizer = tokenizer
        self.embed_dim = embed_dim
        self.pad_to_max_length = pad_to_max_length
        self.max_length = int(text_model.config.max_position_embeddings)

    def forward(self, prompts: list[str]) -> torch.Tensor:
        encoded = self.tokenizer(
            prompts,
            padding="max_length" if self.pad_to_max_length else True,
            truncation=True,
            max_length=self.max_length,
            return_tensors="pt",
        )
        device = self.text_model.embeddings.token_embedding.weight.device
        input_ids = encoded["input_ids"].to(device)
        if self.pad_to_max_length:
            pooled = self.text_model(input_ids=input_ids).pooler_output
        else:
            mask = encoded["attention_mask"].to(device)
            pooled = self.text_model(input_ids=input_ids, attention_mask=mask).pooler_output
        return pooled if self.projection is None else self.projection(pooled)


class HFVisionTower(VisionLanguageModel):
    """What CLIP and SigLIP image towers share: layers, patch embedding, positional interpolation."""

    def __init__(
        self,
        vision_model: nn.Module,
        text_encoder: nn.Module,
        model_id: str,
        embed_dim: int,
        pixel_mean: Sequence[float],
        pixel_std: Sequence[float],
        templates: Sequence[str] = DEFAULT_TEMPLATES,
    ) -> None:
        super().__init__(templates)
        self.embed_dim = embed_dim
        self.vision_model = vision_model
        self.text_encoder = text_encoder
        self.model_id = model_id
        self.pixel_mean = _validate_pixel_stats("pixel_mean", pixel_mean, positive=False)
        self.pixel_std = _validate_pixel_stats("pixel_std", pixel_std, positive=True)
        config = vision_model.config
        self.patch_size = int(config.patch_size)
        self.hidden_dim = int(config.hidden_size)
        num_patch_positions = vision_model.embeddings.position_embedding.weight.shape[0] - self.num_prefix
        side = round(num_patch_positions**0.5)
        if side * side != num_patch_positions:
            raise ValueError(
                f"vision_model: {num_patch_positions} positional embeddings do not form a square grid"
            )
        self.position_grid = (side, side)
        # Checkpoint this backend was built from (model, tokenizer), for save_pretrained; kept in a
        # tuple so nn.Module does not register the shared modules a second time.
        self._checkpoint: tuple[PreTrainedModel, PreTrainedTokenizerBase] | None = None
        text_dim = getattr(text_encoder, "embed_dim", None)
        if text_dim is not None and text_dim != self.embed_dim:
            raise ValueError(
                f"text_encoder: output dimension {text_dim} differs from the image embedding {self.embed_dim}"
            )

    @property
    def layers(self) -> list[nn.Module]:
        return list(self.vision_model.encoder.layers)

    def embed_tokens(self, pixel_values: torch.Tensor, stride: int | None = None) -> TokenGrid:
        if pixel_values.ndim != 4 or pixel_values.shape[1] != 3 or not pixel_values.is_floating_point():
            raise ValueError(
                f"pixel_values: expected float (B, 3, H, W) from preprocess(), got {pixel_values.dtype} "
                f"{tuple(pixel_values.shape)}"
            )
        stride = self.validate_stride(stride, tuple(pixel_values.shape[-2:]))
        embeddings = self.vision_model.embeddings
        conv = embeddings.patch_embedding
        # The checkpoint's patch conv with a smaller stride gives overlapping patches (same weights).
        patches = nn.functional.conv2d(
            pixel_values.to(conv.weight.dtype), conv.weight, conv.bias, stride=stride
        )
        grid = (patches.shape[-2], patches.shape[-1])
        tokens = patches.flatten(2).transpose(1, 2)
        positions = embeddings.position_embedding.weight
        tokens = tokens + interpolate_positions(positions[self.num_prefix :], self.position_grid, grid)
        if self.num_prefix:
            prefix = (embeddings.class_embedding + positions[0]).expand(tokens.shape[0], 1, -1)
            tokens = torch.cat([prefix, tokens], dim=1)
        return TokenGrid(
            tokens=self.pre_norm(tokens),
            grid=grid,
            num_prefix=self.num_prefix,
            patch_size=self.patch_size,
            stride=stride,
        )

    def pre_norm(self, tokens: torch.Tensor) -> torch.Tensor:
        """Norm applied to the embedded tokens before the first layer (identity unless overridden)."""
        return tokens

    def validate_stride(self, stride: int | None, frame: tuple[int, int]) -> int:
        """`stride` must divide the patch size and tile the frame exactly (no pixel left out)."""
        patch = self.patch_size
        if stride is None:
            stride = patch
        divisors = [d for d in range(1, patch + 1) if patch % d == 0]
        if isinstance(stride, bool) or not isinstance(stride, int) or stride not in divisors:
            raise ValueError(
                f"stride: must be an int dividing the patch size {patch}, one of {divisors}; got {stride!r}"
            )
        for name, side in zip(("height", "width"), frame, strict=True):
            if side < patch or (side - patch) % stride:
                raise ValueError(
                    f"images: frame {name} {side} does not tile with patch {patch} and stride {stride}: "
                    f"need {name} = {patch} + k * {stride} (k >= 0); resize with size=(H, W) or change stride"
                )
        return stride

    def embed_prompts(self, prompts: list[str]) -> torch.Tensor:
        return self.text_encoder(prompts)

    def save_pretrained(self, path: str | Path) -> Path:
        """Write weights, config, tokenizer and pixel statistics so `load_model` reads them back."""
        if self._checkpoint is None:
            raise ValueError(f"save_pretrained: {self.model_id!r} was not built from an HF checkpoint")
        model, tokenizer = self._checkpoint
        target = Path(path)
        model.save_pretrained(target)
        tokenizer.save_pretrained(target)
        processor = {
            "image_processor_type": "CLIPImageProcessor" if self.family == "clip" else "SiglipImageProcessor",
            "do_normalize": True,
            "image_mean": list(self.pixel_mean),
            "image_std": list(self.pixel_std),
        }
        (target / "preprocessor_config.json").write_text(json.dumps(processor, indent=2))
        return target


class CLIPBackend(HFVisionTower):
    """CLIP image tower (class-token readout, pre-norm, visual projection) + any text encoder."""

    family: Family = "clip"
    readout: Readout = "class_token"
    num_prefix = 1

    def __init__(
        self,
        vision_model: nn.Module,
        visual_projection: nn.Linear,
        text_encoder: nn.Module,
        model_id: str,
        pixel_mean: Sequence[float] = CLIP_MEAN,
        pixel_std: Sequence[float] = CLIP_STD,
        templates: Sequence[str] = DEFAULT_TEMPLATES,
    ) -> None:
        embed_dim = int(visual_projection.out_features)
        super().__init__(vision_model, text_encoder, model_id, embed_dim, pixel_mean, pixel_std, templates)
        self.visual_projection = visual_projection

    def pre_norm(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.vision_model.pre_layrnorm(tokens)

    def head(self, hidden: torch.Tensor, pool_bias: torch.Tensor | None = None) -> torch.Tensor:
        """Post-layernorm + visual projection of the class token (row 0; (B, 1, C) rows suffice)."""
        if pool_bias is not None:
            raise ValueError(
                "pool_bias: CLIP reads its class token; only attention-pool readouts accept a bias"
            )
        return self.visual_projection(self.vision_model.post_layernorm(hidden[:, 0]))

    def project_tokens(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.visual_projection(self.vision_model.post_layernorm(hidden))


class SiglipBackend(HFVisionTower):
    """SigLIP image tower (no class token; attention-pooling head forms the pooled vector)."""

    family: Family = "siglip"
    readout: Readout = "attention_pool"
    num_prefix = 0

    def __init__(
        self,
        vision_model: nn.Module,
        text_encoder: nn.Module,
        model_id: str,
        pixel_mean: Sequence[float] = SIGLIP_MEAN,
        pixel_std: Sequence[float] = SIGLIP_STD,
        templates: Sequence[str] = DEFAULT_TEMPLATES,
    ) -> None:
        if not getattr(vision_model, "use_head", False):
            raise ValueError(
                "vision_model: SigLIP without its attention-pooling head has no pooled embedding"
            )
        embed_dim = int(vision_model.config.hidden_size)
        super().__init__(vision_model, text_encoder, model_id, embed_dim, pixel_mean, pixel_std, templates)
        hf_attn.mha_projections(self.pool_head.attention)  # fail early on an unexpected head layout

    @property
    def pool_head(self) -> nn.Module:
        return self.vision_model.head

    def head(self, hidden: torch.Tensor, pool_bias: torch.Tensor | None = None) -> torch.Tensor:
        """Post-layernorm + attention pooling; `pool_bias` (B, T) biases the probe's logits per token."""
        normed = self.vision_model.post_layernorm(hidden)
        if pool_bias is None:
            return self.pool_head(normed)
        mha = self.pool_head.attention
        batch = normed.shape[0]
        if pool_bias.shape != (batch, normed.shape[1]):
            raise ValueError(
                f"pool_bias: expected shape {(batch, normed.shape[1])}, got {tuple(pool_bias.shape)}"
            )
        probe = self.pool_head.probe.expand(batch, -1, -1)
        # nn.MultiheadAttention adds a float attn_mask of shape (B * heads, queries, keys) to its logits.
        attn_mask = pool_bias.to(normed.dtype).repeat_interleave(mha.num_heads, dim=0)[:, None, :]
        pooled = mha(probe, normed, normed, attn_mask=attn_mask, need_weights=False)[0]
        return hf_attn.pool_head_finish(self.pool_head, pooled)[:, 0]

    def head_many(self, hidden: torch.Tensor, pool_bias: torch.Tensor) -> torch.Tensor:
        normed = self.vision_model.post_layernorm(hidden)
        pooled = hf_attn.mha_probe_rows(self.pool_head.attention, self.pool_head.probe, normed, pool_bias)
        return hf_attn.pool_head_finish(self.pool_head, pooled)

    def project_tokens(self, hidden: torch.Tensor) -> torch.Tensor:
        """Each token through the pooling head as if the probe attended to it alone."""
        normed = self.vision_model.post_layernorm(hidden)
        return hf_attn.pool_head_finish(
            self.pool_head, hf_attn.mha_value_path(self.pool_head.attention, normed)
        )


def clip_from_hf(
    model: CLIPModel,
    tokenizer: PreTrainedTokenizerBase,
    model_id: str,
    pixel_mean: Sequence[float] = CLIP_MEAN,
    pixel_std: Sequence[float] = CLIP_STD,
) -> CLIPBackend:
    """Wrap a full HF `CLIPModel` and its tokenizer."""
    text = HFTextEncoder(
        model.text_model,
        tokenizer,
        model.text_projection,
        embed_dim=int(model.text_projection.out_features),
        pad_to_max_length=False,
    )
    backend = CLIPBackend(model.vision_model, model.visual_projection, text, model_id, pixel_mean, pixel_std)
    backend._checkpoint = (model, tokenizer)
    return backend


def siglip_from_hf(
    model: SiglipModel,
    tokenizer: PreTrainedTokenizerBase,
    model_id: str,
    pixel_mean: Sequence[float] = SIGLIP_MEAN,
    pixel_std: Sequence[float] = SIGLIP_STD,
) -> SiglipBackend:
    """Wrap a full HF `SiglipModel` and its tokenizer."""
    text = HFTextEncoder(
        model.text_model,
        tokenizer,
        projection=None,  # SigLIP's text tower ends in its own `head` projection
        embed_dim=int(model.text_model.head.out_features),
        pad_to_max_length=True,
    )
    backend = SiglipBackend(model.vision_model, text, model_id, pixel_mean, pixel_std)
    backend._checkpoint = (model, tokenizer)
    return backend


def interpolate_positions(
    positions: torch.Tensor, source_grid: tuple[int, int], target_grid: tuple[int, int]
) -> torch.Tensor:
    """Patch positional embeddings (G*G, C) resized bicubically to (H'*W', C), as HF and DINO do."""
    if tuple(target_grid) == tuple(source_grid):
        return positions
    width = positions.shape[-1]
    image = positions.reshape(1, *source_grid, width).permute(0, 3, 1, 2)
    resized = nn.functional.interpolate(image, size=target_grid, mode="bicubic", align_corners=False)
    return resized.permute(0, 2, 3, 1).reshape(-1, width)


def _validate_pixel_stats(name: str, values: Sequence[float], positive: bool) -> tuple[float, float, float]:
    stats = tuple(float(v) for v in values)
    bad = len(stats) != 3 or not all(math.isfinite(v) for v in stats)
    if bad or (positive and min(stats) <= 0):
        accepted = "three finite positive floats" if positive else "three finite floats"
        raise ValueError(f"{name}: expected {accepted} (one per RGB channel), got {values!r}")
    return stats  # type: ignore[return-value]
