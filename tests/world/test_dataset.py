from __future__ import annotations

import json

import numpy as np
import pytest

from da_engine.world import PAPER_SCENARIOS
from da_engine.world.dataset import FIELDS, FORMAT, CollectConfig, RolloutDataset, collect_rollouts
from da_engine.world.expert import MANEUVERS

CONFIG = CollectConfig(
    episodes=5,
    num_envs=3,
    horizon_s=4.0,
    height=24,
    width=40,
    shard_size=40,
    noise_fraction=1.0,
    noise_std=0.02,
    labels=True,
)
ROWS = [PAPER_SCENARIOS["ID"], PAPER_SCENARIOS["USDNA"]]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> RolloutDataset:
    return RolloutDataset(collect_rollouts(tmp_path_factory.mktemp("ds") / "rollouts", ROWS, CONFIG, seed=3))


def test_format_and_fields(dataset) -> None:
    meta = dataset.meta
    assert meta["format"] == FORMAT and meta["episodes"] == 5 and meta["maneuvers"] == list(MANEUVERS)
    assert set(meta["fields"]) == set(FIELDS)
    assert dataset.num_shards >= 2 and len(dataset) == sum(s["samples"] for s in meta["shards"])
    shard = dataset.load_shard(0)
    n = len(shard["step"])
    assert shard["rgb"].shape == (n, 24, 40, 3) and shard["labels"].shape == (n, 24, 40)
    for name, spec in meta["fields"].items():
        assert str(shard[name].dtype) == spec["dtype"] and list(shard[name].shape[1:]) == spec["shape"]
    assert {sc.code for sc in dataset.scenarios} == {sc.code for sc in ROWS}


def test_content(dataset) -> None:
    data = {
        k: np.concatenate([s[k] for s in dataset.iter_shards()])
        for k in ("episode", "step", "maneuver", "action", "executed", "ego")
    }
    assert sorted(set(data["episode"].tolist())) == [0, 1, 2, 3, 4]
    for e in range(5):  # steps of an episode are consecutive from 0
        steps = data["step"][data["episode"] == e]
        assert steps.tolist() == list(range(steps.size))
    # Noise injection: executed differs from the label, and starts are perturbed (recovery is seen).
    assert np.abs(data["executed"][:, 0] - data["action"][:, 0]).max() > 0.005
    assert (data["maneuver"] == MANEUVERS.index("recovery")).any()
    first = data["step"] == 0
    assert np.abs(data["ego"][first, 4] + 1.75).max() > 0.2  # lateral offsets away from a lane centre


def test_reproducible_and_batched(dataset, tmp_path) -> None:
    again = RolloutDataset(collect_rollouts(tmp_path / "again", ROWS, CONFIG, seed=3))
    assert np.array_equal(again.load_shard(0)["rgb"], dataset.load_shard(0)["rgb"])
    batches = list(dataset.iter_batches(16, shuffle=True, seed=0))
    assert sum(len(b["step"]) for b in batches) == len(dataset)
    with pytest.raises(ValueError, match="already holds"):
        collect_rollouts(tmp_path / "again", ROWS, CONFIG)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "meta.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(ValueError, match="format"):
        RolloutDataset(tmp_path / "bad")
    with pytest.raises(ValueError, match="CollectConfig.episodes"):
        CollectConfig(episodes=0)
