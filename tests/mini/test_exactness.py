"""The dense extractor's exactness checks, run on the `mini` architecture (the shipped model's shape)."""

from __future__ import annotations

import pytest
import torch

from da_engine.features import MaskSpec, dense, dense_reference
from da_engine.models.hf import CLIPBackend
from da_engine.models.mini import MiniConfig, build_mini
from da_engine.models.mini.objective import TRAIN_MASKS, tower_forward

TINY = MiniConfig(width=32, depth=3, heads=2, mlp=64, grid=4)


@pytest.fixture(scope="module")
def tiny_mini() -> CLIPBackend:
    """A random tiny mini whose weights are large enough that masking visibly changes the features."""
    model = build_mini(TINY, seed=0).eval()
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if "layer_norm" not in name and "layrnorm" not in name:
                param.add_(torch.randn(param.shape, generator=generator) * 0.3)
    return model


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return torch.randint(
        0, 256, (2, 32, 48, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2)
    )


@pytest.mark.parametrize("layer", [None, 1, 2])
@pytest.mark.parametrize("mask", [MaskSpec("exp2"), MaskSpec("hard", alpha=1.0), MaskSpec("inv", z=1.0)])
@pytest.mark.parametrize("stride", [16, 8])
def test_masked_matches_the_per_target_reference(tiny_mini, images, layer, mask, stride) -> None:
    fast = dense(tiny_mini, images, "masked", layer=layer, mask=mask, r=-8.0, stride=stride)
    slow = dense_reference(tiny_mini, images, layer=layer, mask=mask, r=-8.0, stride=stride)
    assert fast.features.shape == slow.features.shape
    torch.testing.assert_close(fast.features, slow.features, atol=2e-5, rtol=1e-4)


def test_region_features_match_the_reference(tiny_mini, images) -> None:
    regions = torch.zeros(2, 32, 48, dtype=torch.bool)
    regions[0, :16] = True
    regions[1, 10:30, 5:40] = True
    fast = dense(tiny_mini, images, "masked", regions=regions)
    slow = dense_reference(tiny_mini, images, regions=regions)
    torch.testing.assert_close(fast.features, slow.features, atol=2e-5, rtol=1e-4)


def test_masking_changes_the_features(tiny_mini, images) -> None:
    """Guards the two tests above: with no visible effect of the masks they could not fail."""
    strong = dense(tiny_mini, images, "masked", mask=MaskSpec("hard", alpha=0.0), r=-30.0).features
    weak = dense(tiny_mini, images, "masked", mask=MaskSpec("hard", alpha=0.0), r=-0.01).features
    assert (strong - weak).abs().max() > 1e-2


@pytest.mark.parametrize("setting", TRAIN_MASKS)
@pytest.mark.parametrize("stride", [16, 8])
def test_training_forward_is_the_products_masked_forward(tiny_mini, images, setting, stride) -> None:
    """The dense loss trains exactly the features `dense(..., "masked")` serves at layer L."""
    served = dense(tiny_mini, images, "masked", mask=setting.spec, r=setting.r, stride=stride)
    with torch.no_grad():
        out = tower_forward(tiny_mini, tiny_mini.preprocess(images), setting, stride)
    trained = torch.nn.functional.normalize(out.patches, dim=-1).view_as(served.features)
    torch.testing.assert_close(trained, served.features, atol=1e-5, rtol=1e-4)
    whole = torch.nn.functional.normalize(out.image, dim=-1)
    if stride == 16:
        torch.testing.assert_close(whole, tiny_mini.encode_image(images), atol=1e-5, rtol=1e-4)
