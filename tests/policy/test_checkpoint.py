"""Checkpoints: weights + manifest, sha256-verified loading, shipped-name resolution."""

from __future__ import annotations

import json
import re

import pytest
import torch

from da_engine.policy.checkpoint import LoadedPolicy, load_policy, save_checkpoint
from da_engine.policy.featurizers import PixelFeaturizer
from da_engine.policy.network import DrivingPolicy, PolicyConfig

MANIFEST = {"method": "no_fm", "featurizer": {"kind": "pixels"}, "frame_size": [16, 24], "data_seed": 3}


def _policy() -> DrivingPolicy:
    config = PolicyConfig(in_dim=3, grid=(16, 24), stem="cnn", dim=16, depth=1, heads=2, cnn_channels=(8,))
    policy = DrivingPolicy(config).eval()
    policy.set_action_stats(torch.tensor([[0.0, 8.0], [0.02, 12.0]]))
    return policy


def test_round_trip_restores_weights_and_manifest(tmp_path) -> None:
    policy = _policy()
    save_checkpoint(tmp_path, policy, MANIFEST)
    loaded = load_policy(tmp_path)
    pixels = torch.randint(0, 256, (2, 16, 24, 3), dtype=torch.uint8)
    torch.testing.assert_close(loaded.policy(pixels), policy(pixels))
    assert loaded.method == "no_fm" and loaded.frame_size == (16, 24) and not loaded.policy.training
    assert isinstance(loaded.featurizer(), PixelFeaturizer)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert len(manifest["sha256"]) == 64 and manifest["data_seed"] == 3
    assert manifest["policy_config"]["stem"] == "cnn"


def test_tampered_weights_are_refused(tmp_path) -> None:
    save_checkpoint(tmp_path, _policy(), MANIFEST)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["sha256"] = "0" * 64
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="sha256"):
        load_policy(tmp_path)


def test_manifest_must_say_how_to_feed_the_policy(tmp_path) -> None:
    with pytest.raises(ValueError, match="frame_size"):
        save_checkpoint(tmp_path, _policy(), {"method": "no_fm", "featurizer": {"kind": "pixels"}})


def test_unknown_policy_name_lists_the_shipped_ones(tmp_path) -> None:
    with pytest.raises(ValueError, match="shipped name"):
        load_policy(tmp_path / "nowhere")


def test_shipped_ours_is_ours_no_drift_with_drift_removal_in_front() -> None:
    from da_engine.policy.drift import DEFAULT_PAIRS

    ours, drifting = load_policy("ours_no_drift"), load_policy("ours")
    assert drifting.policy.config.drift_pairs == DEFAULT_PAIRS
    weights = drifting.policy.state_dict()
    for name, value in ours.policy.state_dict().items():
        torch.testing.assert_close(weights[name], value)
    basis = drifting.policy.drift_basis
    torch.testing.assert_close(basis @ basis.T, torch.eye(len(DEFAULT_PAIRS)), atol=1e-5, rtol=0)
    assert drifting.manifest["source"]["sha256"] == ours.manifest["sha256"]
    assert drifting.manifest["featurizer"] == ours.manifest["featurizer"]


def test_shipped_ours_text_is_a_soup_of_the_text_student_and_five_fine_tunes_of_it() -> None:
    ours, text = load_policy("ours"), load_policy("ours_text")
    student, *fine_tunes = text.manifest["soup_of"]
    # The student: `ours` trained on the cross-modal transform at null over exactly the words it reads.
    assert text.manifest["augment"]["kind"] == "cross_modal" and text.manifest["augment"]["threshold"] is None
    assert text.manifest["train_config"]["augment_prob"] == 1.0
    assert text.policy.config.text_vocabulary == tuple(text.manifest["augment"]["bank"]["texts"])
    assert student["source"]["init"]["sha256"] == ours.manifest["sha256"]
    # The others continued from the student: three word swaps (shoulder -> snow | grass, verge -> car, all
    # the ground beyond the road -> snow) and two obstacle swaps (obstacles painted as roadside, as sky).
    for fine_tune in fine_tunes:
        assert fine_tune["init"]["sha256"] == student["sha256"]
    flags = r"--(augment|obstacle-swap|obstacle-swap-with) (\S+)"
    swaps = sorted(tuple(re.findall(flags, f["command"])) for f in fine_tunes)
    assert swaps == [
        (("augment", "docs/policy/shoulder_swap.json"),),
        (("augment", "docs/policy/verge_cars.json"),),
        (("augment", "docs/policy/winter_ground.json"),),
        (("obstacle-swap", "0.5"),),
        (("obstacle-swap", "0.5"), ("obstacle-swap-with", "sky")),
    ]
    assert text.manifest["featurizer"] == ours.manifest["featurizer"]
    _assert_drives(text)


def test_shipped_ivit_baseline_reads_minis_tokens_through_the_same_fovea_as_ours() -> None:
    ivit, ours = load_policy("ivit"), load_policy("ours")
    # The baseline differs from `ours` in its features only: mini's intermediate tokens, not text-aligned.
    assert ivit.method == "ivit" and not ivit.manifest["text_aligned"] and ours.manifest["text_aligned"]
    assert ivit.manifest["featurizer"] == {**ours.manifest["featurizer"], "method": "ivit"}
    assert ivit.manifest["data"]["scenario"] == ours.manifest["data"]["scenario"]
    _assert_drives(ivit)


def test_shipped_mf_baseline_paints_minis_embeddings_of_segment_crops() -> None:
    mf, ours = load_policy("mf"), load_policy("ours")
    assert mf.method == "mf" and mf.manifest["text_aligned"]
    assert mf.manifest["featurizer"]["kind"] == "mf" and mf.manifest["featurizer"]["model_id"] == "mini"
    assert mf.manifest["data"]["scenario"] == ours.manifest["data"]["scenario"]
    _assert_drives(mf)


def _assert_drives(loaded: LoadedPolicy) -> None:
    """The policy's own featurizer turns frames into finite (curvature, speed) actions."""
    frames = torch.randint(0, 256, (2, *loaded.frame_size, 3), dtype=torch.uint8)
    with torch.inference_mode():
        actions = loaded.policy(loaded.featurizer()(frames))
    assert actions.shape == (2, 2) and torch.isfinite(actions).all()


def test_a_derived_checkpoint_records_the_chain_back_to_the_first_training_command() -> None:
    from da_engine.policy.gate import source_entry

    trained = {"sha256": "a" * 64, "command": "python -m da_engine.policy.train --method ours", "init": None}
    wrapped = {"sha256": "b" * 64, "command": "python -m da_engine.policy.drift A", "source": trained}
    entry = source_entry(wrapped)
    # A fine-tune of a drift (or gate) stage keeps the weights that stage wrapped, or its chain ends there.
    assert entry["sha256"] == "b" * 64 and entry["source"]["command"] == trained["command"]
    assert "source" not in source_entry(trained)
