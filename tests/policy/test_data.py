"""Rollout sets, feature sets and the feature cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from da_engine.policy.data import FeatureSet, RolloutSet, featurize_rollouts


def _rollouts(n: int = 6, seed: int = 0) -> RolloutSet:
    rng = np.random.default_rng(seed)
    return RolloutSet(
        frames=rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8),
        actions=rng.normal(size=(n, 2)).astype(np.float32),
        maneuvers=np.array(["lane_stable", "avoidance", "recovery"] * (n // 3)),
        scenarios=np.full(n, "rural-summer-dry-day-car"),
        episodes=np.repeat(np.arange(n // 2), 2),
    )


def test_rollouts_round_trip_and_concatenate(tmp_path) -> None:
    data = _rollouts()
    data.save(tmp_path / "r.npz")
    loaded = RolloutSet.load(tmp_path / "r.npz")
    assert loaded.fingerprint() == data.fingerprint()
    both = RolloutSet.concatenate([data, data.subset(np.array([0, 2]))])
    assert len(both) == 8 and both.maneuvers[-1] == "recovery"


def test_fingerprint_sees_labels_not_only_frames() -> None:
    data, edited = _rollouts(), _rollouts()
    edited.maneuvers[0] = "recovery"
    assert data.fingerprint() != edited.fingerprint()


def test_feature_cache_runs_the_featurizer_once(tmp_path, fakes) -> None:
    featurizer = fakes.MeanColourFeaturizer()
    first = featurize_rollouts(featurizer, _rollouts(), tmp_path, batch_size=4)
    assert featurizer.batch_sizes == [4, 2] and first.features.dtype == torch.float16
    again = featurize_rollouts(featurizer, _rollouts(), tmp_path)
    assert featurizer.batch_sizes == [4, 2]  # served from the cache
    torch.testing.assert_close(again.features, first.features)
    assert again.maneuvers.tolist() == first.maneuvers.tolist() and again.frame_size == (8, 8)
    assert again.text_aligned and again.episodes.tolist() == first.episodes.tolist()
    featurize_rollouts(featurizer, _rollouts(seed=1), tmp_path)
    assert len(featurizer.batch_sizes) == 3 and len(list(tmp_path.glob("*.safetensors"))) == 2


def test_feature_set_subset_keeps_labels_aligned(fakes) -> None:
    features = featurize_rollouts(fakes.MeanColourFeaturizer(), _rollouts())
    part = features.subset(np.array([1, 4]))
    assert part.maneuvers.tolist() == ["avoidance", "avoidance"]
    torch.testing.assert_close(part.actions, features.actions[[1, 4]])
    assert isinstance(part, FeatureSet) and part.grid == (2, 2) and part.dim == 3


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("frames", np.zeros((6, 8, 8, 3), dtype=np.float32), "uint8"),
        ("actions", np.zeros((6, 3), dtype=np.float32), "actions"),
        ("episodes", np.zeros(5), "episodes"),
    ],
)
def test_malformed_rollouts_raise(field: str, value: np.ndarray, match: str) -> None:
    parts = _rollouts().__dict__ | {field: value}
    with pytest.raises(ValueError, match=match):
        RolloutSet(**parts)


def test_obstacle_cover_travels_with_the_samples(tmp_path, fakes) -> None:
    data = _rollouts()  # 8x8 frames: one 8-px cover cell each
    data.obstacle_cover = np.arange(6, dtype=np.uint8)[:, None, None]
    assert data.fingerprint() != _rollouts().fingerprint()  # the cover is part of the content
    data.save(tmp_path / "r.npz")
    loaded = RolloutSet.load(tmp_path / "r.npz")
    assert loaded.obstacle_cover is not None and loaded.obstacle_cover.ravel().tolist() == list(range(6))
    assert loaded.subset(np.array([5])).obstacle_cover.ravel().tolist() == [5]
    features = featurize_rollouts(fakes.MeanColourFeaturizer(), data, tmp_path)
    cached = featurize_rollouts(fakes.MeanColourFeaturizer(), data, tmp_path)
    assert cached.obstacle_cover is not None and cached.obstacle_cover.ravel().tolist() == list(range(6))
    assert features.subset(np.array([2, 3])).obstacle_cover.ravel().tolist() == [2, 3]
    with pytest.raises(ValueError, match="all with obstacle_cover or all without"):
        RolloutSet.concatenate([data, _rollouts()])
    with pytest.raises(ValueError, match="obstacle_cover"):
        FeatureSet.concatenate([features, featurize_rollouts(fakes.MeanColourFeaturizer(), _rollouts())])
    names = ("frames", "actions", "maneuvers", "scenarios", "episodes")
    fields = {name: getattr(data, name) for name in names}
    with pytest.raises(ValueError, match=r"obstacle_cover must be \(N, 1, 1\)"):
        RolloutSet(**fields, obstacle_cover=np.zeros((6, 2, 2), dtype=np.uint8))
