"""Shipped weights of the built-in model: safetensors + manifest.json, verified before every load.

The manifest records how the file was made (command, seed, data size, wall time, machine) and its
sha256. A missing or corrupted file is an error that names the file and the command that rebuilds
it; the default path never falls back to random weights.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

ASSET_DIR = Path(__file__).resolve().parents[2] / "assets" / "mini"
WEIGHTS_NAME = "mini.safetensors"
MANIFEST_NAME = "manifest.json"
REBUILD_COMMAND = "python -m da_engine.models.mini.train"


class WeightsError(ValueError):
    """The built-in model's weight file is missing, unreadable or does not match its manifest."""


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _rebuild_hint(manifest: dict[str, Any] | None) -> str:
    command = (manifest or {}).get("command", REBUILD_COMMAND)
    return f"rebuild it with `{command}` (or reinstall the package)"


def read_manifest(weights: Path) -> dict[str, Any]:
    """The manifest beside a weight file; WeightsError naming both files if absent or malformed."""
    path = weights.with_name(MANIFEST_NAME)
    if not path.is_file():
        raise WeightsError(
            f"manifest {path} for the built-in model weights {weights} is missing; {_rebuild_hint(None)}"
        )
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise WeightsError(f"manifest {path} is not valid JSON ({exc}); {_rebuild_hint(None)}") from exc
    for key in ("sha256", "config", "command"):
        if key not in manifest:
            raise WeightsError(f"manifest {path} lacks the field {key!r}; {_rebuild_hint(manifest)}")
    return manifest


def load_verified(weights: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(state dict, manifest) of a checked weight file."""
    if not weights.is_file():
        raise WeightsError(f"built-in model weights {weights} are missing; {_rebuild_hint(None)}")
    manifest = read_manifest(weights)
    actual = sha256_of(weights)
    if actual != manifest["sha256"]:
        raise WeightsError(
            f"built-in model weights {weights} are corrupted: sha256 {actual} does not match "
            f"{manifest['sha256']} in {weights.with_name(MANIFEST_NAME)}; {_rebuild_hint(manifest)}"
        )
    return load_file(weights), manifest


def machine_description() -> dict[str, Any]:
    """Where a file was built (for the manifest): enough to judge its wall time."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }


def save_verified(state: dict[str, torch.Tensor], directory: Path, manifest: dict[str, Any]) -> Path:
    """Write weights + manifest (with the file's sha256 and size filled in); returns the weight path."""
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / WEIGHTS_NAME
    save_file({k: v.detach().contiguous() for k, v in state.items()}, weights)
    full = {"file": WEIGHTS_NAME, "sha256": sha256_of(weights), "bytes": weights.stat().st_size, **manifest}
    weights.with_name(MANIFEST_NAME).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
    return weights
