"""Tiny real policies for the paper scripts' smoke tests: `random:clip-tiny` features, seconds to train."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from da_engine.models import load_model
from da_engine.policy.checkpoint import save_checkpoint
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.featurizers import build_featurizer
from da_engine.policy.seeds import train_seeds, validation_seeds
from da_engine.policy.trainer import TrainConfig, policy_config_for, train_policy

TINY_FRAMES = (32, 48)
TINY_COLLECT = CollectConfig(horizon_s=2.0, frame_size=TINY_FRAMES, batch_envs=4)


def train_tiny(method: str, out: Path, model_id: str = "random:clip-tiny") -> Path:
    """A `method` policy behaviour-cloned on 4 short ID episodes, saved as a loadable checkpoint."""
    model = load_model(model_id) if method != "no_fm" else None
    featurizer = build_featurizer(method, model)
    train = featurize_rollouts(featurizer, collect_expert_rollouts("ID", train_seeds(0, 4), TINY_COLLECT))
    val = featurize_rollouts(featurizer, collect_expert_rollouts("ID", validation_seeds(0, 2), TINY_COLLECT))
    config = policy_config_for(method, train, dim=16, depth=1, heads=2)
    result = train_policy(config, train, val, TrainConfig(epochs=2, batch_size=16))
    manifest = {
        "method": method,
        "featurizer": featurizer.to_config(),
        "frame_size": list(TINY_FRAMES),
        "command": f"tests/paper/conftest.py train_tiny({method!r})",
    }
    return save_checkpoint(out, result.policy, manifest)


@pytest.fixture(scope="session")
def tiny_policies(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("policies")
    return {method: train_tiny(method, root / method) for method in ("ours", "no_fm")}
