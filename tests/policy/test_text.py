"""`python -m da_engine.policy.text`: a checkpoint that drives on the text features of its words."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from da_engine.latent import ConceptBank, cross_modal, transform_from_spec
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.gate import gate_checkpoint
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.text import main, text_vocabulary
from da_engine.world.labels import SCENE_CONCEPTS


def test_text_stage_drives_the_checkpoint_as_the_cross_modal_transform_at_null(tmp_path) -> None:
    out = main(["ours", "--out", str(tmp_path / "ours_text"), "--threads", "1"])
    source, stamped = load_policy("ours"), load_policy(out)
    assert stamped.policy.config.text_vocabulary == SCENE_CONCEPTS
    assert stamped.manifest["source"]["sha256"] == source.manifest["sha256"]
    assert stamped.manifest["featurizer"] == source.manifest["featurizer"]
    assert stamped.manifest["stage"] == "text reading (untrained)"
    bank = ConceptBank.from_model(load_model("mini"), list(SCENE_CONCEPTS))
    config = source.policy.config
    features = torch.nn.functional.normalize(torch.randn(3, *config.grid, config.in_dim), dim=-1)
    with torch.no_grad():
        expected = source.policy.eval()(cross_modal(features, bank, None).features)
        torch.testing.assert_close(stamped.policy.eval()(features), expected)
    with pytest.raises(ValueError, match="reads text features"):
        gate_checkpoint(str(out), ["roadside"], 0.02, episodes=1, data_seed=0)


def test_a_temperature_reads_each_patch_as_the_softmax_mixture_of_the_words(tmp_path) -> None:
    # Re-reading a text-reading checkpoint replaces its reading (weights untouched), never stacks one.
    out = main(["ours_text", "--out", str(tmp_path / "soft"), "--temperature", "0.02", "--threads", "1"])
    hard, soft = load_policy("ours_text"), load_policy(out)
    assert soft.policy.config.text_temperature == 0.02 and soft.manifest["text"]["temperature"] == 0.02
    assert soft.manifest["source"]["sha256"] == hard.manifest["sha256"]
    weights, before = soft.policy.state_dict(), hard.policy.state_dict()
    assert all(torch.equal(weights[name], value) for name, value in before.items() if name != "text_basis")
    # The words' text features are recomputed: equal up to the host's float rounding (1.4e-7 measured on
    # an AMD EPYC host against the shipped ones).
    torch.testing.assert_close(weights["text_basis"], before["text_basis"], atol=1e-6, rtol=0)
    basis, config = soft.policy.text_basis, hard.policy.config
    reader = DrivingPolicy(replace(config, text_vocabulary=())).eval()  # the same weights, reading as given
    reader.load_state_dict({name: value for name, value in weights.items() if name != "text_basis"})
    features = torch.nn.functional.normalize(torch.randn(2, *config.grid, config.in_dim), dim=-1)
    with torch.no_grad():
        mixture = torch.softmax(features @ basis.T / 0.02, dim=-1) @ basis
        torch.testing.assert_close(soft.policy(features), reader(mixture))
        best = basis[(features @ basis.T).argmax(-1)]
        torch.testing.assert_close(hard.policy(features), reader(best))
        # A patch that is a word's own text feature (a latent swap's output) still reads as that word.
        words = torch.arange(config.grid[0] * config.grid[1]) % len(basis)
        text = basis[words].reshape(1, *config.grid, -1)
        torch.testing.assert_close(soft.policy(text), reader(text), atol=1e-4, rtol=0)


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"text_temperature": -0.1}, "text_temperature is a cosine scale >= 0"),
        ({"text_temperature": 0.02, "text_vocabulary": ()}, "needs a text_vocabulary"),
    ],
)
def test_text_temperature_is_checked(config, message) -> None:
    base = load_policy("ours_text").policy.config
    with pytest.raises(ValueError, match=message):
        replace(base, **config)


@pytest.mark.parametrize("words", [[], ["road", "road"], ["road", " "]])
def test_text_vocabulary_is_scene_or_distinct_words(words) -> None:
    with pytest.raises(ValueError, match="vocabulary: expected 'scene' or distinct non-empty words"):
        text_vocabulary(words)
    assert text_vocabulary(["scene"]) == SCENE_CONCEPTS
    assert text_vocabulary(["road", "car"]) == ("road", "car")


@pytest.mark.parametrize(
    "path",
    [
        "docs/policy/shoulder_swap.json",
        "docs/policy/verge_cars.json",
        "docs/policy/winter_ground.json",
        "docs/policy/city_ground.json",
        "docs/policy/city_street.json",
    ],
)
def test_language_augmentations_of_ours_text_swap_only_the_words_they_name(path) -> None:
    # Every scene word at every place of a grid, as `ours_text` reads it before and after the file's swap.
    reader = load_policy("ours_text").policy
    transform, config = transform_from_spec(path, load_model("mini"))
    words = torch.arange(len(SCENE_CONCEPTS)).repeat(40)
    grid = reader.text_basis[words].reshape(1, 40, len(SCENE_CONCEPTS), -1)
    read = (transform(grid, torch.Generator().manual_seed(0)) @ reader.text_basis.T).argmax(-1).flatten()
    changed = read != words
    mapping = {
        SCENE_CONCEPTS.index(s): {SCENE_CONCEPTS.index(t) for t in ts} for s, ts in config["mapping"].items()
    }
    assert set(words[changed].tolist()) == set(mapping)  # every named word is swapped somewhere, no other
    assert all(int(r) in mapping[int(w)] for w, r in zip(words[changed], read[changed], strict=True))
    for source in mapping:  # each named word is swapped at about the file's rate
        assert abs(changed[words == source].float().mean().item() - config["prob"]) < 0.25
