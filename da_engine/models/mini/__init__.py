"""The built-in `mini` vision-language model (`load_model("mini")`), trained by this project.

`load_model("mini")` loads the shipped, checksum-verified weights; `load_model("mini:<file>")` loads
another weight file made by `python -m da_engine.models.mini.train` (a manifest must sit beside it).
"""

from __future__ import annotations

import torch

from da_engine.models.base import VisionLanguageModel
from da_engine.models.mini.model import MODEL_ID, MiniConfig, build_mini, image_tower_state, load_mini
from da_engine.models.mini.text import TEXT_DIM, MiniLMTextEncoder
from da_engine.models.mini.weights import REBUILD_COMMAND, WeightsError
from da_engine.models.registry import register_backend


def _factory(spec: str, device: torch.device, dtype: torch.dtype) -> VisionLanguageModel:
    return load_mini(spec or None)  # load_model moves it to device / dtype


register_backend(MODEL_ID, _factory)

__all__ = [
    "MODEL_ID",
    "REBUILD_COMMAND",
    "TEXT_DIM",
    "MiniConfig",
    "MiniLMTextEncoder",
    "WeightsError",
    "build_mini",
    "image_tower_state",
    "load_mini",
]
