"""`load_model(model_id)`: one entry point from a model id to a `VisionLanguageModel`.

Accepted ids:

- `random:<preset>`: seeded random-init presets for tests and benchmarks (`RANDOM_PRESETS`).
- `clip:<dir or hub id>`, `siglip:<dir or hub id>`: HF checkpoints. A directory is read offline;
  anything else is a hub id, which the user asked for explicitly, so it may be downloaded.
- a plain local checkpoint directory: the family is read from its `config.json`.
- any prefix a plugin registered with `register_backend` (the built-in `mini` model registers
  itself when `da_engine.models.mini` is imported; `load_model("mini")` imports it on demand).
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from huggingface_hub import hf_hub_download
from huggingface_hub.errors import EntryNotFoundError
from transformers import AutoTokenizer, CLIPModel, SiglipModel

from da_engine.models.base import Family, VisionLanguageModel
from da_engine.models.hf import (
    CLIP_MEAN,
    CLIP_STD,
    SIGLIP_MEAN,
    SIGLIP_STD,
    HFVisionTower,
    clip_from_hf,
    siglip_from_hf,
)
from da_engine.models.presets import RANDOM_PRESETS, build_random
from da_engine.models.text import validate_templates

# factory(spec, device, dtype): `spec` is what follows "prefix:" ("" for a bare prefix like "mini").
BackendFactory = Callable[[str, torch.device, torch.dtype], VisionLanguageModel]

# Prefixes whose backends live in optional packages that register themselves on import.
_PLUGIN_MODULES = {"mini": "da_engine.models.mini"}
_WEIGHT_FILES = (
    "model.safetensors",
    "model.safetensors.index.json",
    "pytorch_model.bin",
    "pytorch_model.bin.index.json",
)
_FAMILY_DEFAULT_STATS = {"clip": (CLIP_MEAN, CLIP_STD), "siglip": (SIGLIP_MEAN, SIGLIP_STD)}


class ModelNotFoundError(ValueError):
    """The model id names nothing loadable (unknown form, missing directory, no weights or tokenizer)."""


def _accepted_forms() -> str:
    presets = ", ".join(f"'random:{name}'" for name in RANDOM_PRESETS)
    plugins = sorted((set(_REGISTRY) | set(_PLUGIN_MODULES)) - _BUILTIN_PREFIXES)
    return (
        f"accepted: {presets}, 'clip:<local dir or hub id>', 'siglip:<local dir or hub id>', "
        f"a local checkpoint directory with config.json, or a registered backend {plugins}"
    )


def register_backend(prefix: str, factory: BackendFactory, replace: bool = False) -> None:
    """Make `load_model("<prefix>")` / `load_model("<prefix>:<spec>")` call `factory(spec, device, dtype)`."""
    if not isinstance(prefix, str) or not prefix.isidentifier():
        raise ValueError(f"prefix: expected an identifier such as 'mini', got {prefix!r}")
    if prefix in _BUILTIN_PREFIXES:
        raise ValueError(f"prefix: {prefix!r} is built in; accepted: any other identifier")
    if not callable(factory):
        raise ValueError(
            f"factory: expected a callable (spec, device, dtype) -> VisionLanguageModel, got {factory!r}"
        )
    existing = _REGISTRY.get(prefix)
    if existing is not None and existing is not factory and not replace:
        raise ValueError(f"prefix: {prefix!r} is already registered; pass replace=True to override it")
    _REGISTRY[prefix] = factory


def registered_backends() -> list[str]:
    """Prefixes `load_model` accepts right now (plugins appear once imported)."""
    return sorted(_REGISTRY)


def load_model(
    model_id: str,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    templates: Sequence[str] | None = None,
) -> VisionLanguageModel:
    """Load `model_id` (see the module docstring), on `device` in `dtype`, in eval mode."""
    if not isinstance(model_id, str) or not model_id.strip():
        raise ModelNotFoundError(
            f"model_id: expected a non-empty string, got {model_id!r}; {_accepted_forms()}"
        )
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype: expected a floating torch.dtype such as torch.float32, got {dtype!r}")
    device = torch.device(device)
    prefix, _, spec = model_id.partition(":")
    if prefix not in _REGISTRY and prefix in _PLUGIN_MODULES:
        importlib.import_module(_PLUGIN_MODULES[prefix])
    if prefix in _REGISTRY:
        model = _REGISTRY[prefix](spec, device, dtype)
    elif Path(model_id).expanduser().is_dir():
        model = _load_directory(Path(model_id).expanduser(), None, model_id, device, dtype)
    else:
        raise ModelNotFoundError(f"model_id: unknown model {model_id!r}; {_accepted_forms()}")
    if templates is not None:
        model.templates = validate_templates(templates)
    return model.to(device=device, dtype=dtype).eval()


def _random_factory(spec: str, device: torch.device, dtype: torch.dtype) -> VisionLanguageModel:
    if spec not in RANDOM_PRESETS:
        raise ModelNotFoundError(
            f"model_id: unknown random preset {spec!r}; accepted: {[f'random:{n}' for n in RANDOM_PRESETS]}"
        )
    return build_random(spec, f"random:{spec}")


def _family_factory(family: Family) -> BackendFactory:
    def factory(spec: str, device: torch.device, dtype: torch.dtype) -> VisionLanguageModel:
        model_id = f"{family}:{spec}"
        if not spec:
            raise ModelNotFoundError(
                f"model_id: {model_id!r} names no checkpoint; expected '{family}:<dir or hub id>'"
            )
        path = Path(spec).expanduser()
        if path.exists():
            return _load_directory(path, family, model_id, device, dtype)
        if spec.startswith((".", "/", "~")) or spec.count("/") > 1:
            raise ModelNotFoundError(f"model_id: directory {spec!r} of {model_id!r} does not exist")
        return _load_hub(spec, family, model_id, dtype)

    return factory


def _load_directory(
    path: Path, family: Family | None, model_id: str, device: torch.device, dtype: torch.dtype
) -> HFVisionTower:
    if not path.is_dir():
        raise ModelNotFoundError(f"model_id: {str(path)!r} of {model_id!r} is not a directory")
    config_file = path / "config.json"
    if not config_file.is_file():
        raise ModelNotFoundError(f"model_id: {str(path)!r} has no config.json, so it is not an HF checkpoint")
    if not any((path / name).is_file() for name in _WEIGHT_FILES):
        raise ModelNotFoundError(
            f"model_id: {str(path)!r} has no weights; expected one of {list(_WEIGHT_FILES)}"
        )
    model_type = json.loads(config_file.read_text()).get("model_type")
    if model_type not in _FAMILY_DEFAULT_STATS:
        raise ModelNotFoundError(
            f"model_id: {str(path)!r} holds model_type {model_type!r}; "
            f"accepted: {list(_FAMILY_DEFAULT_STATS)}"
        )
    if family is not None and model_type != family:
        raise ModelNotFoundError(
            f"model_id: {model_id!r} asks for {family} but {str(path)!r} holds {model_type}"
        )
    return _build(str(path), model_type, model_id, dtype, local_files_only=True)


def _load_hub(hub_id: str, family: Family, model_id: str, dtype: torch.dtype) -> HFVisionTower:
    try:
        return _build(hub_id, family, model_id, dtype, local_files_only=False)
    except OSError as error:  # offline, unknown repo, or missing files on the hub
        raise ModelNotFoundError(
            f"model_id: could not fetch hub checkpoint {hub_id!r} for {model_id!r}: {error}"
        ) from error


def _build(
    source: str, family: Family, model_id: str, dtype: torch.dtype, local_files_only: bool
) -> HFVisionTower:
    model_class = CLIPModel if family == "clip" else SiglipModel
    model = model_class.from_pretrained(source, dtype=dtype, local_files_only=local_files_only)
    try:
        tokenizer = AutoTokenizer.from_pretrained(source, local_files_only=local_files_only)
    except (OSError, ValueError) as error:
        raise ModelNotFoundError(f"model_id: {model_id!r} has no usable tokenizer files: {error}") from error
    mean, std = _pixel_stats(source, family, local_files_only)
    wrap = clip_from_hf if family == "clip" else siglip_from_hf
    return wrap(model.eval(), tokenizer, model_id, mean, std)


def _pixel_stats(source: str, family: Family, local_files_only: bool) -> tuple[list[float], list[float]]:
    """image_mean / image_std from the checkpoint's preprocessor_config.json, else the family's defaults."""
    default_mean, default_std = _FAMILY_DEFAULT_STATS[family]
    config_file = Path(source) / "preprocessor_config.json"
    if not config_file.is_file() and not local_files_only:
        try:
            config_file = Path(hf_hub_download(source, "preprocessor_config.json"))
        except (OSError, EntryNotFoundError):  # a checkpoint without one uses the family's statistics
            return list(default_mean), list(default_std)
    if not config_file.is_file():
        return list(default_mean), list(default_std)
    config = json.loads(config_file.read_text())
    return list(config.get("image_mean", default_mean)), list(config.get("image_std", default_std))


_REGISTRY: dict[str, BackendFactory] = {
    "random": _random_factory,
    "clip": _family_factory("clip"),
    "siglip": _family_factory("siglip"),
}
_BUILTIN_PREFIXES = frozenset(_REGISTRY)
