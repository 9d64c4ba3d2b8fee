"""The one interface every vision-language backend implements.

A backend is a ViT-style image tower plus a text encoder that map into one joint space. The dense
feature extractor (`da_engine.features`) drives the image tower layer by layer, so a backend exposes
its pieces (token embedding, encoder layers, head) rather than only a black-box `encode_image`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

Family = Literal["clip", "siglip"]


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
    embed_dim: int  # joint-space dimension D
    patch_size: int

    @property
    @abstractmethod
    def layers(self) -> list[nn.Module]:
        """The image tower's encoder layers, in order (the real modules, with their own attention)."""

    @abstractmethod
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """Validate and normalise frames to the tower's pixel_values (B, 3, H, W) float."""

    @abstractmethod
    def embed_tokens(self, pixel_values: torch.Tensor, stride: int | None = None) -> TokenGrid:
        """Patch embedding + (interpolated) positional embedding + any pre-norm; stride < patch overlaps."""

    @abstractmethod
    def head(self, hidden: torch.Tensor) -> torch.Tensor:
        """Final hidden states (B, T, C) of the last layer -> unnormalised joint-space vector (B, D)."""

    @abstractmethod
    def encode_text(self, texts: list[str], templates: list[str] | None = None) -> torch.Tensor:
        """(N, D) L2-normalised text embeddings, template-ensembled, cached by (model, template, text)."""

    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        """(B, D) L2-normalised image embeddings of whole frames."""
        hidden = self.embed_tokens(self.preprocess(images)).tokens
        for layer in self.layers:
            hidden = run_layer(layer, hidden)
        return nn.functional.normalize(self.head(hidden), dim=-1)


def run_layer(layer: nn.Module, hidden: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """One HF encoder layer with an optional additive attention bias (B or 1, 1, T, T)."""
    out = layer(hidden, bias)
    return out[0] if isinstance(out, tuple) else out
