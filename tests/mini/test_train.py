"""Training: seeded determinism, exact resume, and the run that writes verified weights."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from da_engine.models.mini import MiniConfig, load_mini
from da_engine.models.mini import train as train_module
from da_engine.models.mini.data import LabelledFrames, TrainSet, build_trainset
from da_engine.models.mini.train import TrainConfig, Trainer, learning_rate

TINY = MiniConfig(width=32, depth=2, heads=2, mlp=64, grid=4)
CONFIG = TrainConfig(
    frames=4,
    val_frames=2,
    steps=4,
    crop_batch=2,
    warmup=1,
    stride_mix=((16, 0.4, 4), (8, 0.4, 2), (4, 0.2, 2)),
    threads=1,
    log_every=2,
    val_every=4,
    deep_layers=(1,),
    model=TINY,
)


@pytest.fixture
def trainset(frames: LabelledFrames, text_tower) -> TrainSet:
    return build_trainset(frames, text_tower, seed=0)


def _weights(trainer: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.model.state_dict().items()}


def test_two_runs_from_one_seed_are_identical(trainset: TrainSet) -> None:
    first, second = Trainer(CONFIG, trainset), Trainer(CONFIG, trainset)
    stats = [first.train_step() for _ in range(2)]
    assert stats == [second.train_step() for _ in range(2)]
    assert all(
        torch.equal(a, b) for a, b in zip(_weights(first).values(), _weights(second).values(), strict=True)
    )
    other = Trainer(TrainConfig(**{**CONFIG.__dict__, "seed": 1}), trainset)
    other.train_step()
    assert not torch.equal(
        _weights(other)["visual_projection.weight"], _weights(first)["visual_projection.weight"]
    )


def test_resuming_from_a_checkpoint_continues_exactly(trainset: TrainSet, tmp_path: Path) -> None:
    straight = Trainer(CONFIG, trainset)
    for _ in range(4):
        straight.train_step()
    interrupted = Trainer(CONFIG, trainset)
    for _ in range(2):
        interrupted.train_step()
    train_module.save_checkpoint(interrupted, tmp_path / "checkpoint.pt")
    resumed = Trainer(CONFIG, trainset)
    resumed.load_state(torch.load(tmp_path / "checkpoint.pt", weights_only=False))
    for _ in range(2):
        resumed.train_step()
    for name, value in _weights(straight).items():
        torch.testing.assert_close(_weights(resumed)[name], value, rtol=0, atol=0, msg=name)


def test_checkpoint_of_another_config_is_refused(trainset: TrainSet, tmp_path: Path) -> None:
    trainer = Trainer(CONFIG, trainset)
    train_module.save_checkpoint(trainer, tmp_path / "checkpoint.pt")
    other = Trainer(TrainConfig(**{**CONFIG.__dict__, "lr": 5e-4}), trainset)
    with pytest.raises(ValueError, match="different TrainConfig"):
        other.load_state(torch.load(tmp_path / "checkpoint.pt", weights_only=False))


def test_learning_rate_warms_up_then_decays() -> None:
    config = TrainConfig(steps=100, warmup=10, lr=1e-3, min_lr=1e-5)
    assert learning_rate(config, 0) == pytest.approx(1e-4)
    assert learning_rate(config, 10) == pytest.approx(1e-3)
    assert learning_rate(config, 100) == pytest.approx(1e-5)
    with pytest.raises(ValueError, match="stride_mix"):
        TrainConfig(stride_mix=((12, 1.0, 8),))


def test_run_writes_verified_weights_and_manifest(
    frames, text_tower, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(train_module, "render_labelled", lambda count, seed: frames)
    monkeypatch.setattr(train_module, "MiniLMTextEncoder", lambda: text_tower)
    monkeypatch.setattr(train_module, "validate", lambda *args: 0.5)
    logs: list[str] = []
    path = train_module.run(
        CONFIG, tmp_path / "run", tmp_path / "out", "python -m da_engine.models.mini.train", logs.append
    )
    manifest = json.loads(path.with_name("manifest.json").read_text())
    assert manifest["seed"] == 0 and manifest["config"] == TINY.to_dict()
    assert (
        manifest["data"]["frames"] == 4
        and manifest["train_seconds"] >= 0
        and "cpu_count" in manifest["machine"]
    )
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    assert any("step 4/4" in line for line in logs)
    load_mini(path)  # verifies the checksum it wrote
    # A second run finds the finished checkpoint and the cached training set: no new steps.
    logs.clear()
    train_module.run(CONFIG, tmp_path / "run", tmp_path / "out", None, logs.append)
    assert any("resumed" in line and "step 4" in line for line in logs)
    assert not any(line.startswith("step 1/") for line in logs)


def test_command_line_sets_the_config(tmp_path: Path) -> None:
    config, run_dir, out = train_module.parse_args(
        [
            "--seed",
            "3",
            "--frames",
            "10",
            "--steps",
            "7",
            "--run-dir",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert (config.seed, config.frames, config.steps) == (3, 10, 7)
    assert run_dir == tmp_path and out == tmp_path / "o"
    assert train_module.parse_args([])[0] == TrainConfig()


def test_trainer_needs_the_default_class_prompts(trainset: TrainSet) -> None:
    """Half the dense steps train the product's default query per class; a set without it is refused."""
    trainer = Trainer(CONFIG, trainset)
    assert trainset.texts[int(trainer.canonical_bank[trainset.classes.index("road")])] == "a photo of a road."
    broken = TrainSet.from_state({**trainset.state(), "texts": [t + "!" for t in trainset.texts]})
    with pytest.raises(ValueError, match="default class prompts"):
        Trainer(CONFIG, broken)


def test_zoom_crops_frames_and_labels_alike() -> None:
    frames = torch.zeros(2, 32, 48, 3, dtype=torch.uint8)
    labels = torch.zeros(2, 32, 48, dtype=torch.uint8)
    frames[:, :16, :24] = 200  # top-left quarter bright, labelled 7
    labels[:, :16, :24] = 7
    zoomed_frames, zoomed_labels = train_module.zoom(frames, labels, 2.0, torch.Generator().manual_seed(0))
    assert zoomed_frames.shape == frames.shape and zoomed_labels.shape == labels.shape
    bright = zoomed_frames[..., 0] > 100
    assert ((zoomed_labels == 7) == bright).float().mean() > 0.95  # labels follow their pixels
    columns = torch.arange(48, dtype=torch.uint8).expand(2, 32, 48) // 2  # 24 distinct values per row
    zoomed_columns = train_module.zoom(frames, columns.contiguous(), 2.0, torch.Generator().manual_seed(0))[1]
    assert len(zoomed_columns[0, 0].unique()) < 24  # zoomed in: fewer source columns fill the frame
    unchanged = train_module.zoom(frames, labels, 1.0, torch.Generator().manual_seed(0))
    assert torch.equal(unchanged[1], labels)


def test_rare_frames_are_drawn_more_often(trainset: TrainSet) -> None:
    trainer = Trainer(CONFIG, trainset)
    with_deer = torch.tensor([i % 2 == 1 for i in range(len(trainset.frames))])  # handmade: odd frames
    assert torch.all(trainer.frame_weight[with_deer] == 1 + CONFIG.rare_boost)
    assert torch.all(trainer.frame_weight[~with_deer] == 1)
