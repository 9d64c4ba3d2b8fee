"""Vision-language backends behind one interface (`VisionLanguageModel`) and `load_model(model_id)`."""

from da_engine.models.base import Family, Readout, TokenGrid, VisionLanguageModel, run_layer
from da_engine.models.hf import (
    CLIPBackend,
    HFTextEncoder,
    HFVisionTower,
    SiglipBackend,
    clip_from_hf,
    siglip_from_hf,
)
from da_engine.models.presets import RANDOM_PRESETS, RandomPreset, TowerSpec
from da_engine.models.registry import (
    BackendFactory,
    ModelNotFoundError,
    load_model,
    register_backend,
    registered_backends,
)
from da_engine.models.text import DEFAULT_TEMPLATES, ENSEMBLE_TEMPLATES, TextEmbeddingCache

__all__ = [
    "DEFAULT_TEMPLATES",
    "ENSEMBLE_TEMPLATES",
    "RANDOM_PRESETS",
    "BackendFactory",
    "CLIPBackend",
    "Family",
    "HFTextEncoder",
    "HFVisionTower",
    "ModelNotFoundError",
    "RandomPreset",
    "Readout",
    "SiglipBackend",
    "TextEmbeddingCache",
    "TokenGrid",
    "TowerSpec",
    "VisionLanguageModel",
    "clip_from_hf",
    "load_model",
    "register_backend",
    "registered_backends",
    "run_layer",
    "siglip_from_hf",
]
