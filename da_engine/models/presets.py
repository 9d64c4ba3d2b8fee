"""Random-init presets built from configs: deterministic models for tests and benchmarks.

They have the real HF architectures (so every code path is the one a checkpoint runs) and seeded
random weights. The text towers use the byte-level tokenizer in `tokenizer.py`; nothing here is
meaningful as a vision-language model, only as a workload.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from transformers import CLIPConfig, CLIPModel, SiglipConfig, SiglipModel

from da_engine.models import tokenizer as byte_tok
from da_engine.models.base import Family
from da_engine.models.hf import HFVisionTower, clip_from_hf, siglip_from_hf


@dataclass(frozen=True)
class TowerSpec:
    width: int
    depth: int
    heads: int
    mlp: int


@dataclass(frozen=True)
class RandomPreset:
    family: Family
    vision: TowerSpec
    text: TowerSpec
    image_size: int  # the square size the positional-embedding grid is trained for
    patch_size: int
    embed_dim: int  # joint space D (SigLIP: must equal the vision width)
    context_length: int = 64
    seed: int = 0
    # CLIP's `initializer_factor`. CLIP's default init (std 0.02) gives near-uniform attention in a
    # tiny tower, so the tiny preset scales it up until masking changes the features measurably
    # (tests then have something to catch). SigLIP's Xavier init needs no help and ignores it.
    init_scale: float = 1.0


RANDOM_PRESETS: dict[str, RandomPreset] = {
    "clip-b16": RandomPreset(
        family="clip",
        vision=TowerSpec(width=768, depth=12, heads=12, mlp=3072),
        text=TowerSpec(width=512, depth=12, heads=8, mlp=2048),
        image_size=224,
        patch_size=16,
        embed_dim=512,
        context_length=77,
    ),
    "clip-tiny": RandomPreset(
        family="clip",
        vision=TowerSpec(width=32, depth=4, heads=4, mlp=64),
        text=TowerSpec(width=32, depth=2, heads=2, mlp=64),
        image_size=32,
        patch_size=16,
        embed_dim=24,
        init_scale=8.0,
    ),
    "siglip-tiny": RandomPreset(
        family="siglip",
        vision=TowerSpec(width=32, depth=4, heads=4, mlp=64),
        text=TowerSpec(width=24, depth=2, heads=2, mlp=48),
        image_size=32,
        patch_size=16,
        embed_dim=32,
    ),
}


def _tower_kwargs(spec: TowerSpec) -> dict[str, int]:
    return {
        "hidden_size": spec.width,
        "num_hidden_layers": spec.depth,
        "num_attention_heads": spec.heads,
        "intermediate_size": spec.mlp,
    }


def _text_kwargs(preset: RandomPreset) -> dict[str, int]:
    return {
        **_tower_kwargs(preset.text),
        "vocab_size": byte_tok.VOCAB_SIZE,
        "max_position_embeddings": preset.context_length,
        "bos_token_id": byte_tok.BOS_ID,
        "eos_token_id": byte_tok.EOS_ID,
        "pad_token_id": byte_tok.PAD_ID,
    }


def build_random(name: str, model_id: str) -> HFVisionTower:
    """The preset `name` with weights drawn from its seed; the global RNG state is left untouched."""
    preset = RANDOM_PRESETS[name]
    vision = {
        **_tower_kwargs(preset.vision),
        "image_size": preset.image_size,
        "patch_size": preset.patch_size,
    }
    tokenizer = byte_tok.byte_level_tokenizer(preset.context_length)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(preset.seed)
        if preset.family == "clip":
            config = CLIPConfig(
                text_config={**_text_kwargs(preset), "initializer_factor": preset.init_scale},
                vision_config={**vision, "initializer_factor": preset.init_scale},
                projection_dim=preset.embed_dim,
                initializer_factor=preset.init_scale,
            )
            return clip_from_hf(CLIPModel(config).eval(), tokenizer, model_id)
        if preset.vision.width != preset.embed_dim:
            raise ValueError(f"preset {name}: SigLIP's pooled dimension is its vision width")
        config = SiglipConfig(
            text_config={**_text_kwargs(preset), "projection_size": preset.embed_dim},
            vision_config=vision,
        )
        return siglip_from_hf(SiglipModel(config).eval(), tokenizer, model_id)
