"""The one interface every vision-language backend implements.

A backend is a ViT-style image tower plus a text encoder that map into one joint space. The dense
feature extractor (`da_engine.features`) drives the image tower layer by layer, so a backend exposes
its pieces (token embedding, encoder layers, head) rather than only a black-box `encode_image`.

Conventions shared by every backend:

- Frames enter as uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1] (torch or numpy). The whole
  frame is kept: no centre crop, only an optional resize the caller asks for.
- Token sequences are `[prefix tokens] + H' * W' patch tokens` in row-major grid order; `num_prefix`
  is 1 for CLIP's class token and 0 for SigLIP.
- `readout` says where the pooled vector is formed: `"class_token"` (the head reads position 0 only,
  so `head` accepts (B, 1, C) class rows) or `"attention_pool"` (a probe attends over all tokens).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from da_engine.models.text import DEFAULT_TEMPLATES, TextEmbeddingCache, validate_concepts, validate_templates

Family = Literal["clip", "siglip"]
Readout = Literal["class_token", "attention_pool"]

# How many prompts go through the text tower at once; bounds memory for long concept lists.
_TEXT_BATCH = 256


@dataclass(frozen=True)
class TokenGrid:
    """Tokens entering the first encoder layer and how they map onto the frame."""

    tokens: torch.Tensor  # (B, T, C): [class token] + H' * W' patch tokens, row-major
    grid: tuple[int, int]  # (H', W') patch grid
    num_prefix: int  # tokens before the patches (1 for a class token, 0 for SigLIP)
    patch_size: int
    stride: int


class VisionLanguageModel(ABC, nn.Module):
    """Image tower + text encoder in one joint embedding space.

    Images enter as uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1]; the whole frame is kept
    (no centre crop) and non-square frames work through interpolated positional embeddings.
    """

    model_id: str
    family: Family
    readout: Readout
    embed_dim: int  # joint-space dimension D
    hidden_dim: int  # width C of the image tower's tokens
    patch_size: int
    num_prefix: int
    pixel_mean: tuple[float, float, float]
    pixel_std: tuple[float, float, float]

    def __init__(self, templates: Sequence[str] = DEFAULT_TEMPLATES) -> None:
        super().__init__()
        self.templates: tuple[str, ...] = validate_templates(templates)
        self.text_cache = TextEmbeddingCache()

    # ----------------------------------------------------------------------------------- image tower
    @property
    @abstractmethod
    def layers(self) -> list[nn.Module]:
        """The image tower's encoder layers, in order (the real modules, with their own attention)."""

    @abstractmethod
    def embed_tokens(self, pixel_values: torch.Tensor, stride: int | None = None) -> TokenGrid:
        """Patch embedding + (interpolated) positional embedding + any pre-norm; stride < patch overlaps."""

    @abstractmethod
    def head(self, hidden: torch.Tensor, pool_bias: torch.Tensor | None = None) -> torch.Tensor:
        """Final hidden states (B, T, C) of the last layer -> unnormalised joint-space vector (B, D).

        `pool_bias` (B, T) is an additive bias on the attention-pooling probe's logits over the tokens
        (attention-pool readouts only; a class-token readout has no attention to bias).
        """

    def head_many(self, hidden: torch.Tensor, pool_bias: torch.Tensor) -> torch.Tensor:
        """`head` under J probe biases per sequence at once: (B, T, C), (B, J, T) -> (B, J, D).

        Only attention-pool readouts have a probe to bias; the dense extractor's cheap pooling-mask
        path calls this instead of J separate heads.
        """
        raise ValueError(
            f"pool_bias: {self.model_id!r} has a {self.readout} readout; "
            "only attention_pool readouts accept one"
        )

    @abstractmethod
    def project_tokens(self, hidden: torch.Tensor) -> torch.Tensor:
        """Every token of (B, T, C) final hidden states mapped alone into the joint space: (B, T, D).

        The path a single token takes through the head (final norm + projection, or the pooling head's
        value path), used by the one-pass dense baselines.
        """

    def preprocess(
        self, images: torch.Tensor | np.ndarray, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        """Validate frames and normalise them to pixel_values (B, 3, H, W) in the model's dtype/device.

        `size=(H, W)` resizes the whole frame (bilinear, antialiased); nothing is ever cropped.
        """
        pixels = frames_to_unit_float(images)
        if size is not None:
            height, width = _validate_size(size, self.patch_size)
            pixels = nn.functional.interpolate(
                pixels, size=(height, width), mode="bilinear", align_corners=False, antialias=True
            )
        height, width = pixels.shape[-2:]
        if height < self.patch_size or width < self.patch_size:
            raise ValueError(
                f"images: frame {height}x{width} is smaller than one {self.patch_size}x{self.patch_size} "
                f"patch; accepted frames are at least {self.patch_size} pixels on each side"
            )
        param = next(self.parameters())
        mean = torch.tensor(self.pixel_mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(self.pixel_std, dtype=torch.float32).view(1, 3, 1, 1)
        return ((pixels - mean) / std).to(device=param.device, dtype=param.dtype)

    @torch.inference_mode()
    def encode_image(
        self, images: torch.Tensor | np.ndarray, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        """(B, D) L2-normalised image embeddings of whole frames."""
        hidden = self.embed_tokens(self.preprocess(images, size)).tokens
        for layer in self.layers:
            hidden = run_layer(layer, hidden)
        return nn.functional.normalize(self.head(hidden), dim=-1)

    # ------------------------------------------------------------------------------------ text tower
    @abstractmethod
    def embed_prompts(self, prompts: list[str]) -> torch.Tensor:
        """Finished prompt strings -> unnormalised (N, D) text-tower outputs (no templates, no cache)."""

    @torch.inference_mode()
    def encode_text(self, texts: list[str], templates: Sequence[str] | None = None) -> torch.Tensor:
        """(N, D) L2-normalised text embeddings, template-ensembled, cached by (model, template, text).

        With several templates, each prompt's embedding is normalised, the templates are averaged and
        the mean is re-normalised (CLIP's zero-shot ensembling).
        """
        concepts = validate_concepts(texts)
        chosen = self.templates if templates is None else validate_templates(templates)
        wanted = [(template, concept) for concept in concepts for template in chosen]
        missing = [key for key in wanted if not self.text_cache.contains(self.model_id, *key)]
        for start in range(0, len(missing), _TEXT_BATCH):
            batch = missing[start : start + _TEXT_BATCH]
            prompts = [template.replace("{}", concept) for template, concept in batch]
            embeddings = nn.functional.normalize(self.embed_prompts(prompts).float(), dim=-1)
            for (template, concept), embedding in zip(batch, embeddings, strict=True):
                self.text_cache.put(self.model_id, template, concept, embedding)
        stacked = torch.stack([self.text_cache.get(self.model_id, *key) for key in wanted])
        per_concept = stacked.view(len(concepts), len(chosen), -1).mean(dim=1)
        return nn.functional.normalize(per_concept, dim=-1)


def run_layer(layer: nn.Module, hidden: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """One HF encoder layer with an optional additive attention bias (B or 1, 1, T, T)."""
    out = layer(hidden, bias)
    return out[0] if isinstance(out, tuple) else out


def frames_to_unit_float(images: torch.Tensor | np.ndarray) -> torch.Tensor:
    """uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1] -> float32 (B, 3, H, W) in [0, 1] on CPU."""
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(np.ascontiguousarray(images))
    if not isinstance(images, torch.Tensor):
        raise ValueError(
            f"images: expected a torch.Tensor or numpy.ndarray, got {type(images).__name__}; accepted: "
            "uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1]"
        )
    if images.dtype == torch.uint8:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(
                f"images: uint8 frames must have shape (B, H, W, 3), got {tuple(images.shape)}"
                + ("; add a batch dimension" if images.ndim == 3 else "")
            )
        return images.cpu().permute(0, 3, 1, 2).float().div_(255.0)
    if images.is_floating_point():
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(
                f"images: float frames must have shape (B, 3, H, W), got {tuple(images.shape)}"
                + ("; add a batch dimension" if images.ndim == 3 else "")
            )
        pixels = images.detach().cpu().float()
        if not torch.isfinite(pixels).all():
            raise ValueError("images: float frames contain NaN or inf; accepted values are finite, in [0, 1]")
        low, high = pixels.min().item(), pixels.max().item()
        if low < 0.0 or high > 1.0:
            raise ValueError(
                f"images: float frames must lie in [0, 1], got range [{low:.4g}, {high:.4g}]; "
                "pass uint8 for 0..255 data"
            )
        return pixels
    raise ValueError(
        f"images: unsupported dtype {images.dtype}; accepted: torch.uint8 (B, H, W, 3) or a float dtype "
        "(B, 3, H, W) in [0, 1]"
    )


def _validate_size(size: tuple[int, int], patch_size: int) -> tuple[int, int]:
    if (
        not isinstance(size, tuple | list)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in size)
    ):
        raise ValueError(f"size: expected (height, width) as two ints, got {size!r}")
    height, width = size
    if height < patch_size or width < patch_size:
        raise ValueError(f"size: each side must be >= the patch size {patch_size}, got {size!r}")
    return height, width
