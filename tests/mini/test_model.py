"""The mini architecture: config validation, text tower, positional start."""

from __future__ import annotations

import pickle

import pytest
import torch

from da_engine.models.mini import TEXT_DIM, MiniConfig, MiniLMTextEncoder, build_mini
from da_engine.models.mini.model import init_sincos_positions, sincos_grid

TINY = MiniConfig(width=32, depth=2, heads=2, mlp=64, grid=4)


def test_config_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="divisible by heads"):
        MiniConfig(width=30, heads=4)
    with pytest.raises(ValueError, match="embed_dim must be 384"):
        MiniConfig(embed_dim=512)
    with pytest.raises(ValueError, match="depth must be a positive int"):
        MiniConfig(depth=0)
    with pytest.raises(ValueError, match="unknown fields"):
        MiniConfig.from_dict({"width": 32, "colour": 1})
    assert MiniConfig.from_dict(TINY.to_dict()) == TINY


def test_default_model_is_a_few_million_parameters_and_small_on_disk() -> None:
    model = build_mini(MiniConfig(), seed=0)
    trained = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("text_encoder."))
    assert 1_000_000 < trained < 6_000_000 and trained * 4 < 25 * 2**20


def test_sincos_positions_are_local() -> None:
    codes = torch.nn.functional.normalize(sincos_grid(6, 64), dim=-1).view(6, 6, -1)
    near = (codes[2, 2] * codes[2, 3]).sum()
    far = (codes[2, 2] * codes[5, 0]).sum()
    assert near > far + 0.1
    model = build_mini(TINY, seed=0)
    init_sincos_positions(model)
    positions = model.vision_model.embeddings.position_embedding.weight
    torch.testing.assert_close(positions[1:], 0.5 * sincos_grid(4, 32))
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos_grid(4, 30)


def test_builds_are_seeded_and_leave_the_global_rng_alone() -> None:
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    first = build_mini(TINY, seed=5)
    assert torch.equal(torch.rand(1), before)
    second = build_mini(TINY, seed=5)
    assert torch.equal(first.visual_projection.weight, second.visual_projection.weight)


def test_text_tower_pools_over_real_tokens_only() -> None:
    """Mean pooling must ignore padding: a prompt's vector does not depend on its batch-mates."""
    tower = MiniLMTextEncoder()
    assert tower._loaded is None  # nothing is loaded until the first prompt
    alone = tower(["a deer"])
    padded = tower(["a deer", "a long prompt: a red pickup truck parked on a snowy country road at night"])
    torch.testing.assert_close(padded[0], alone[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(padded.norm(dim=-1), torch.ones(2))
    assert alone.shape == (1, TEXT_DIM)
    with pytest.raises(ValueError, match="prompts"):
        tower(["ok", " "])


def test_a_pickled_text_tower_leaves_the_loaded_transformer_behind_and_encodes_the_same() -> None:
    tower = MiniLMTextEncoder()
    expected = tower(["a deer"])
    assert tower._loaded is not None
    data = pickle.dumps(tower)
    assert len(data) < 100_000  # the 22M-parameter transformer stays behind (it pickles to ~90 MB)
    copy = pickle.loads(data)
    assert copy._loaded is None and tower._loaded is not None  # the original keeps its own
    torch.testing.assert_close(copy(["a deer"]), expected)
