"""Policy checkpoints: ``policy.safetensors`` + ``manifest.json`` in one directory.

The manifest says what the weights are and how to rebuild them: method, policy config, featurizer
config (with the model id), camera frame size, the sha256 of the weights file, the command that
trained them, the data seed and seed ranges, and the training/validation metrics. Loading verifies the
sha256, so a manifest never vouches for weights it was not written with.

Shipped policies live in ``da_engine/assets/policies/<name>/``; `load_policy("ours")` finds them by name.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safetensors.torch import load_file, save_file

from da_engine.policy.featurizers import Featurizer, featurizer_from_config
from da_engine.policy.network import DrivingPolicy, PolicyConfig

if TYPE_CHECKING:
    from da_engine.models.base import VisionLanguageModel

WEIGHTS = "policy.safetensors"
MANIFEST = "manifest.json"
SHIPPED_DIR = Path(__file__).resolve().parent.parent / "assets" / "policies"


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass
class LoadedPolicy:
    """A policy in eval mode plus its manifest; `featurizer()` rebuilds what feeds it."""

    policy: DrivingPolicy
    manifest: dict[str, Any]

    @property
    def method(self) -> str:
        return str(self.manifest["method"])

    @property
    def frame_size(self) -> tuple[int, int]:
        height, width = self.manifest["frame_size"]
        return int(height), int(width)

    def featurizer(self, model: VisionLanguageModel | None = None) -> Featurizer:
        return featurizer_from_config(self.manifest["featurizer"], model)


def save_checkpoint(directory: str | Path, policy: DrivingPolicy, manifest: dict[str, Any]) -> Path:
    """Write weights + manifest (``method``, ``featurizer``, ``frame_size`` required); returns the dir."""
    missing = {"method", "featurizer", "frame_size"} - manifest.keys()
    if missing:
        raise ValueError(f"manifest must include {sorted(missing)}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / WEIGHTS
    state = {name: tensor.detach().contiguous() for name, tensor in policy.state_dict().items()}
    save_file(state, str(weights))
    full = {
        **manifest,
        "policy_config": policy.config.to_dict(),
        "weights": WEIGHTS,
        "sha256": sha256_file(weights),
        "created_at": manifest.get("created_at", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())),
    }
    (directory / MANIFEST).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
    return directory


def resolve_policy_path(name_or_path: str | Path) -> Path:
    """A shipped policy name (``ours``, ``no_fm``) or a checkpoint directory."""
    path = Path(name_or_path)
    if (path / MANIFEST).exists():
        return path
    shipped = SHIPPED_DIR / str(name_or_path)
    if (shipped / MANIFEST).exists():
        return shipped
    available = sorted(p.name for p in SHIPPED_DIR.glob("*") if (p / MANIFEST).exists())
    raise ValueError(
        f"policy must be a checkpoint directory holding {MANIFEST} or a shipped name {available}, "
        f"got {str(name_or_path)!r}"
    )


def load_policy(name_or_path: str | Path) -> LoadedPolicy:
    """Load a checkpoint (verifying its sha256) into an eval-mode `DrivingPolicy`."""
    directory = resolve_policy_path(name_or_path)
    manifest = json.loads((directory / MANIFEST).read_text())
    weights = directory / manifest.get("weights", WEIGHTS)
    actual = sha256_file(weights)
    if actual != manifest["sha256"]:
        raise ValueError(
            f"checkpoint {directory}: {weights.name} has sha256 {actual}, manifest says {manifest['sha256']}"
        )
    policy = DrivingPolicy(PolicyConfig.from_dict(manifest["policy_config"]))
    policy.load_state_dict(load_file(str(weights)))
    return LoadedPolicy(policy.eval(), manifest)
