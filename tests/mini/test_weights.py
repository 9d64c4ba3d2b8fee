"""Loading the built-in model: shipped weights offline, verified checksums, clear errors."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest
import torch

from da_engine.models import load_model
from da_engine.models.mini import (
    REBUILD_COMMAND,
    MiniConfig,
    WeightsError,
    build_mini,
    image_tower_state,
    load_mini,
)
from da_engine.models.mini.weights import ASSET_DIR, MANIFEST_NAME, WEIGHTS_NAME, save_verified

TINY = MiniConfig(width=32, depth=2, heads=2, mlp=64, grid=4)
SHIPPED = ASSET_DIR / WEIGHTS_NAME


@pytest.fixture
def tiny_weights(tmp_path: Path) -> Path:
    model = build_mini(TINY, seed=0)
    manifest = {"command": REBUILD_COMMAND + " --seed 0", "seed": 0, "config": TINY.to_dict()}
    return save_verified(image_tower_state(model), tmp_path / "tiny", manifest)


def test_saved_weights_load_back_identically(tiny_weights: Path) -> None:
    model = load_mini(tiny_weights)
    reference = build_mini(TINY, seed=0)
    for name, value in image_tower_state(reference).items():
        assert torch.equal(model.state_dict()[name], value), name
    assert not any(k.startswith("text_encoder.") for k in image_tower_state(model))
    via_registry = load_model(f"mini:{tiny_weights}")
    assert via_registry.model_id == f"mini:{tiny_weights}" and not via_registry.training


def test_corrupted_weights_name_the_file_and_the_rebuild_command(tiny_weights: Path, tmp_path: Path) -> None:
    broken_dir = tmp_path / "broken"
    shutil.copytree(tiny_weights.parent, broken_dir)
    broken = broken_dir / WEIGHTS_NAME
    data = bytearray(broken.read_bytes())
    data[-1] ^= 0xFF  # flip one byte inside the tensor data
    broken.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="corrupted") as info:
        load_mini(broken)
    assert str(broken) in str(info.value) and "python -m da_engine.models.mini.train --seed 0" in str(
        info.value
    )


def test_missing_weights_or_manifest_are_clear_errors(tiny_weights: Path, tmp_path: Path) -> None:
    with pytest.raises(WeightsError, match="missing") as info:
        load_mini(tmp_path / "nowhere" / WEIGHTS_NAME)
    assert REBUILD_COMMAND in str(info.value)
    tiny_weights.with_name(MANIFEST_NAME).unlink()
    with pytest.raises(WeightsError, match="manifest"):
        load_mini(tiny_weights)


def test_weights_of_another_shape_are_rejected(tiny_weights: Path) -> None:
    manifest_path = tiny_weights.with_name(MANIFEST_NAME)
    manifest = json.loads(manifest_path.read_text())
    manifest["config"]["width"] = 64
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(WeightsError, match="do not fit"):
        load_mini(tiny_weights)


@pytest.mark.skipif(
    not SHIPPED.is_file(), reason=f"shipped weights {SHIPPED} not built yet ({REBUILD_COMMAND})"
)
def test_shipped_weights_load_offline_and_fast(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    started = time.perf_counter()
    model = load_model("mini")
    assert time.perf_counter() - started < 5.0
    assert model.model_id == "mini" and model.embed_dim == 384
    frames = torch.zeros(1, 96, 160, 3, dtype=torch.uint8)
    assert model.encode_image(frames).shape == (1, 384)
    text = model.encode_text(["deer", "car"])
    assert text.shape == (2, 384) and torch.allclose(text.norm(dim=-1), torch.ones(2))
