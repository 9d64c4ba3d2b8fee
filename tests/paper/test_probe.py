"""The linear maneuver probe on synthetic features whose maneuver is planted in one patch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from da_engine.analysis.probe import (
    ProbeConfig,
    anchor_centres,
    centre_distances,
    fit_centres,
    fit_probe,
    plot_coefficients,
    run_probe,
)
from da_engine.evaluate import EvaluationCancelled
from da_engine.latent import ConceptBank
from da_engine.models import load_model

CONCEPTS = ("asphalt", "pine", "sedan", "dusk")
MANEUVER_OF_CLUSTER = {0: "lane_stable", 1: "avoidance", 2: "recovery"}


def synthetic(
    episodes: int = 30, frames: int = 6, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2, 3, 4) features: every patch is a noisy axis e_k; patch (1, 1)'s cluster is the maneuver."""
    rng = np.random.default_rng(seed)
    n = episodes * frames
    cluster = rng.integers(0, 4, size=(n, 2, 3))
    key = rng.integers(0, 3, size=n)
    cluster[:, 1, 1] = key
    features = np.eye(4, dtype=np.float32)[cluster] + rng.normal(0, 0.05, (n, 2, 3, 4)).astype(np.float32)
    maneuvers = np.array([MANEUVER_OF_CLUSTER[k] for k in key])
    return features, maneuvers, np.repeat(np.arange(100, 100 + episodes), frames)


def axis_bank() -> ConceptBank:
    return ConceptBank(CONCEPTS, torch.eye(4), "synthetic")


def test_centres_find_the_planted_clusters_and_anchor_to_their_concepts() -> None:
    features, _, _ = synthetic()
    centres = fit_centres(features, clusters=4, seed=0, max_patches=500)
    assert centres.shape == (4, 4)
    assert sorted(np.argmax(centres, axis=1).tolist()) == [0, 1, 2, 3]  # one centre per axis
    names, scores = anchor_centres(centres, axis_bank(), top=2)
    assert [row[0] for row in names] == [CONCEPTS[i] for i in np.argmax(centres, axis=1)]
    assert all(row[0] > 0.95 > row[1] for row in scores)  # best match ~1, runner-up ~0


def test_distances_are_euclidean_per_patch_and_centre() -> None:
    features = np.random.default_rng(1).normal(size=(3, 2, 2, 5)).astype(np.float32)
    centres = np.random.default_rng(2).normal(size=(4, 5)).astype(np.float32)
    expected = np.linalg.norm(features[..., None, :] - centres, axis=-1)
    np.testing.assert_allclose(centre_distances(features, centres), expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="D=5"):
        centre_distances(features, centres[:, :3])


def test_probe_reads_the_maneuver_from_held_out_trajectories() -> None:
    features, maneuvers, episodes = synthetic()
    config = ProbeConfig(clusters=4, train_trajectories=10, test_trajectories=20)
    report = fit_probe(features, maneuvers, episodes, axis_bank(), config)
    assert report.train_episodes == list(range(100, 110)) and report.test_episodes == list(range(110, 130))
    assert not set(report.train_episodes) & set(report.test_episodes)
    assert report.accuracy > 0.9
    assert set(report.scores) == set(MANEUVER_OF_CLUSTER.values())
    assert all(s.balanced_accuracy > 0.9 for s in report.scores.values())
    # The decisive weights sit on the planted patch.
    for weights in report.coefficients.values():
        assert weights.shape == (2, 3, 4)
        assert np.unravel_index(np.abs(weights).argmax(), weights.shape)[:2] == (1, 1)
    assert report.to_dict()["maneuvers"]["avoidance"]["test_frames"] == report.scores["avoidance"].test_frames


def test_shuffled_labels_give_chance_accuracy() -> None:
    features, maneuvers, episodes = synthetic()
    shuffled = np.random.default_rng(3).permutation(maneuvers)
    report = fit_probe(features, shuffled, episodes, axis_bank(), ProbeConfig(test_trajectories=20))
    assert report.accuracy < 0.6


def test_bad_inputs_raise() -> None:
    features, maneuvers, episodes = synthetic(episodes=4)
    with pytest.raises(ValueError, match="clusters"):
        ProbeConfig(clusters=1)
    with pytest.raises(ValueError, match="train_trajectories"):
        fit_probe(features, maneuvers, episodes, axis_bank(), ProbeConfig(train_trajectories=4))
    with pytest.raises(ValueError, match="two classes"):
        fit_probe(
            features, np.full(len(features), "lane_stable"), episodes, axis_bank(), ProbeConfig(2, 2, 2)
        )
    with pytest.raises(ValueError, match="one maneuver"):
        fit_probe(features, maneuvers[:-1], episodes, axis_bank())


def test_heat_maps_are_written(tmp_path) -> None:
    features, maneuvers, episodes = synthetic()
    report = fit_probe(features, maneuvers, episodes, axis_bank(), ProbeConfig(test_trajectories=20))
    path = plot_coefficients(report, tmp_path / "probe.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_probe_on_real_rollouts_with_the_engine_signature() -> None:
    model = load_model("random:clip-tiny")
    config = ProbeConfig(train_trajectories=2, test_trajectories=2, horizon_s=2.0, frame_size=(32, 48))
    report = run_probe(model, "ID", clusters=3, concepts=["road", "tree", "sky"], seed=0, config=config)
    assert len(report.centres) == 3 and report.scenario == "rural-summer-dry-day-car"
    assert all(isinstance(c, str) for top in report.cluster_concepts for c in top)
    assert report.train_episodes == [0, 1] and report.test_episodes == [2, 3]  # evaluation seeds
    with pytest.raises(EvaluationCancelled):
        run_probe(model, "ID", clusters=3, seed=0, config=config, should_stop=lambda: True)
