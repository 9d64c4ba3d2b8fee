"""The built-in `mini` model: a small CLIP-architecture image tower aligned to a frozen MiniLM.

The image tower is a plain `transformers` CLIP vision transformer (class token, pre-norm, post-norm)
plus a linear projection into MiniLM's 384-d sentence space, wrapped in the same `CLIPBackend` the
HF CLIP checkpoints use, so `da_engine.features` treats it exactly like CLIP. Only the image tower
is trained; its weights ship in `da_engine/assets/mini/`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn
from transformers import CLIPVisionConfig, CLIPVisionModel

from da_engine.models.hf import CLIPBackend
from da_engine.models.mini.text import TEXT_DIM, MiniLMTextEncoder
from da_engine.models.mini.weights import ASSET_DIR, WEIGHTS_NAME, WeightsError, load_verified

MODEL_ID = "mini"
# DriveWorld's frames are rendered in sRGB with natural statistics; CLIP's constants serve as well as any.
PIXEL_MEAN = (0.48145466, 0.4578275, 0.40821073)
PIXEL_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class MiniConfig:
    """Image-tower shape. `grid` is the side of the square positional-embedding grid; frames of any
    size that tiles with the patch (96x160 by default) use it bicubically interpolated."""

    width: int = 192
    depth: int = 6
    heads: int = 3
    mlp: int = 768
    patch: int = 16
    grid: int = 10
    embed_dim: int = TEXT_DIM

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"MiniConfig.{f.name} must be a positive int, got {value!r}")
        if self.width % self.heads:
            raise ValueError(f"MiniConfig.width ({self.width}) must be divisible by heads ({self.heads})")
        if self.embed_dim != TEXT_DIM:
            raise ValueError(
                f"MiniConfig.embed_dim must be {TEXT_DIM} (MiniLM's space), got {self.embed_dim}"
            )

    def to_dict(self) -> dict[str, int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MiniConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"MiniConfig: unknown fields {sorted(unknown)}; accepted: {sorted(known)}")
        return cls(**data)

    def vision_config(self) -> CLIPVisionConfig:
        return CLIPVisionConfig(
            hidden_size=self.width,
            intermediate_size=self.mlp,
            num_hidden_layers=self.depth,
            num_attention_heads=self.heads,
            patch_size=self.patch,
            image_size=self.patch * self.grid,
            projection_dim=self.embed_dim,
        )


def build_mini(config: MiniConfig, seed: int | None = None, model_id: str = MODEL_ID) -> CLIPBackend:
    """A `mini` model with freshly initialised image tower (seeded if `seed` is given)."""
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        vision = CLIPVisionModel(config.vision_config())
        projection = nn.Linear(config.width, config.embed_dim, bias=False)
    return CLIPBackend(vision, projection, MiniLMTextEncoder(), model_id, PIXEL_MEAN, PIXEL_STD)


def sincos_grid(side: int, width: int) -> torch.Tensor:
    """(side * side, width) fixed 2-D sine-cosine position codes (half the channels per axis, as MAE)."""
    if width % 4:
        raise ValueError(f"width must be divisible by 4 for 2-D sine-cosine codes, got {width}")
    quarter = width // 4
    freq = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    rows, cols = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    parts = []
    for axis in (rows.reshape(-1), cols.reshape(-1)):
        angle = axis[:, None].double() * freq[None]
        parts += [angle.sin(), angle.cos()]
    return torch.cat(parts, dim=1).float()


@torch.no_grad()
def init_sincos_positions(model: CLIPBackend, scale: float = 0.5) -> None:
    """Start the patch positional embeddings from 2-D sine-cosine codes (still learned afterwards).

    Nearby patches then have similar codes from step one, so attention can be local early on; a ViT
    trained from scratch on little data learns much faster from this start than from noise.
    """
    positions = model.vision_model.embeddings.position_embedding.weight
    side = model.position_grid[0]
    positions[model.num_prefix :] = scale * sincos_grid(side, positions.shape[1])


def image_tower_state(model: CLIPBackend) -> dict[str, torch.Tensor]:
    """The trained parameters (image tower + projection); the frozen text tower ships with its wheel."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith("text_encoder.")}


def load_mini(weights: str | Path | None = None) -> CLIPBackend:
    """The built-in model from verified weights (default: the shipped file); never a random init."""
    path = ASSET_DIR / WEIGHTS_NAME if weights is None or weights == "" else Path(weights).expanduser()
    state, manifest = load_verified(path)
    config = MiniConfig.from_dict(manifest["config"])
    model_id = MODEL_ID if weights in (None, "") else f"{MODEL_ID}:{path}"
    model = build_mini(config, model_id=model_id)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # tensor shapes disagree with the manifest's config
        raise WeightsError(
            f"built-in model weights {path} do not fit their manifest's {config}: {exc}"
        ) from exc
    missing = [k for k in missing if not k.startswith("text_encoder.")]
    if missing or unexpected:
        raise WeightsError(
            f"built-in model weights {path} do not fit their manifest's {config}: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}"
        )
    return model.eval()
