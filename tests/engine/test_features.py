"""Dense features: batched `masked` equals the per-target reference, masks, regions, baselines, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from da_engine.features import MaskSpec, dense, dense_reference, key_bias, patch_masks
from da_engine.models import load_model

ATOL = 1e-4  # the bound for batched vs reference, fp32


@pytest.fixture(scope="module")
def clip_tiny():
    return load_model("random:clip-tiny")


@pytest.fixture(scope="module")
def siglip_tiny():
    return load_model("random:siglip-tiny")


@pytest.fixture(scope="module", params=["clip", "siglip"])
def model(request: pytest.FixtureRequest, clip_tiny, siglip_tiny):
    return clip_tiny if request.param == "clip" else siglip_tiny


def _frames(batch: int = 1, height: int = 96, width: int = 160, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))


def _assert_matches_reference(model, frames, **options) -> torch.Tensor:
    max_batch = options.pop("max_batch", 32)
    batched = dense(model, frames, method="masked", max_batch=max_batch, **options)
    reference = dense_reference(model, frames, **options)
    assert batched.features.shape == reference.features.shape
    assert (batched.grid, batched.stride, batched.layer) == (
        reference.grid,
        reference.stride,
        reference.layer,
    )
    difference = (batched.features - reference.features).abs().max().item()
    assert difference <= ATOL, f"batched vs reference max abs diff {difference:.3g}"
    return batched.features


# ------------------------------------------------------------------------------------ exactness
@pytest.mark.parametrize("depth_offset", [0, 2], ids=["l=L", "l=L-2"])
@pytest.mark.parametrize("kind", ["hard", "exp2"])
def test_batched_masked_matches_reference_overlapping_non_square(model, depth_offset: int, kind: str) -> None:
    frames = _frames(1, 96, 160)
    layer = len(model.layers) - depth_offset
    features = _assert_matches_reference(model, frames, layer=layer, mask=kind, r=-8.0, stride=8)
    assert features.shape == (1, 11, 19, model.embed_dim)  # grid = 1 + (size - patch) // stride
    torch.testing.assert_close(features.norm(dim=-1), torch.ones(1, 11, 19))
    # Masks must matter: patch features differ from each other and from the unmasked image feature.
    spread = features.flatten(1, 2).std(dim=1).mean().item()
    assert spread > 100 * ATOL, (
        f"patch features barely differ (spread {spread:.3g}); the check would be vacuous"
    )


@pytest.mark.parametrize(("layer_from_top", "max_batch"), [(1, 5), (1, 1000), (3, 7)])
def test_chunked_batches_of_images_match_reference(model, layer_from_top: int, max_batch: int) -> None:
    layer = len(model.layers) + 1 - layer_from_top
    _assert_matches_reference(
        model, _frames(2, 48, 96), layer=layer, mask=MaskSpec("hard", 1.5, 1.0), max_batch=max_batch
    )


@pytest.mark.parametrize("layer_from_top", [0, 1, 3], ids=["head only", "l=L", "l=L-2"])
def test_siglip_pooling_mask_matches_reference(siglip_tiny, layer_from_top: int) -> None:
    layer = len(siglip_tiny.layers) + 1 - layer_from_top
    features = _assert_matches_reference(
        siglip_tiny, _frames(1, 96, 160), layer=layer, stride=8, pool_mask=True
    )
    if layer_from_top == 1:
        without_pool_mask = dense(siglip_tiny, _frames(1, 96, 160), layer=layer, stride=8).features
        assert (features - without_pool_mask).abs().max() > 100 * ATOL  # pool_mask changes the result


def test_masking_from_layer_one_with_a_point_window_isolates_each_patch(clip_tiny) -> None:
    """With m^(j) one-hot at every layer, patch j's feature depends on patch j's pixels only."""
    frames = _frames(1, 48, 80)
    options = {"layer": 1, "mask": MaskSpec("hard", alpha=0.0), "r": -1e4}
    before = dense(clip_tiny, frames, **options).features[0]
    changed = frames.clone()
    changed[:, :, 16:32, 32:48] = torch.rand(3, 16, 16)  # patch (1, 2)
    after = dense(clip_tiny, changed, **options).features[0]
    moved = (after - before).norm(dim=-1) > 1e-4
    expected = torch.zeros(3, 5, dtype=torch.bool)
    expected[1, 2] = True
    assert torch.equal(moved, expected)


def test_last_layer_masking_costs_one_forward_of_rows(clip_tiny) -> None:
    """At l = L every layer runs once; the last layer's MLP sees the N targets' class rows only."""
    rows_seen: list[list[int]] = [[] for _ in clip_tiny.layers]
    hooks = [
        layer.mlp.register_forward_hook(
            lambda _m, args, _o, i=i: rows_seen[i].append(args[0][..., 0].numel())
        )
        for i, layer in enumerate(clip_tiny.layers)
    ]
    try:
        dense(clip_tiny, _frames(2, 48, 80))
        tokens = 1 + 3 * 5
        assert rows_seen[:-1] == [[2 * tokens]] * (len(clip_tiny.layers) - 1)
        assert rows_seen[-1] == [2 * 15]
        for seen in rows_seen:
            seen.clear()
        dense(clip_tiny, _frames(2, 48, 80), layer=len(clip_tiny.layers) - 1, max_batch=4)
        # Deep masking: exact per-target passes, in blocks of at most max_batch (image, target) sequences.
        assert max(rows_seen[-2]) <= 4 * tokens and sum(rows_seen[-2]) == 2 * 15 * tokens
    finally:
        for hook in hooks:
            hook.remove()


def test_default_layer_is_the_last_and_uint8_equals_float(clip_tiny) -> None:
    frames = (_frames(1, 32, 48) * 255).round().to(torch.uint8)
    as_uint8 = dense(clip_tiny, frames.permute(0, 2, 3, 1).numpy())
    as_float = dense(clip_tiny, frames.float() / 255, layer=len(clip_tiny.layers))
    torch.testing.assert_close(as_uint8.features, as_float.features)
    assert as_uint8.layer == len(clip_tiny.layers) and as_uint8.method == "masked" and as_uint8.text_aligned


def test_size_resizes_before_extraction(clip_tiny) -> None:
    out = dense(clip_tiny, _frames(1, 48, 80), size=(96, 160), stride=16)
    assert out.grid == (6, 10) and out.features.shape[1:3] == (6, 10)


# ---------------------------------------------------------------------------------------- masks
def test_mask_functions_follow_the_paper() -> None:
    grid = (3, 4)
    exp2 = patch_masks(grid, MaskSpec("exp2", z=2.0))
    inv = patch_masks(grid, MaskSpec("inv", z=1.0))
    hard = patch_masks(grid, MaskSpec("hard", alpha=1.0, z=math.inf))
    # target (0, 0) = index 0; patch (2, 3) = index 11 is at L2 distance sqrt(13), L1 5, Linf 3
    assert exp2[0, 11].item() == pytest.approx(2 ** -math.sqrt(13))
    assert inv[0, 11].item() == pytest.approx(1 / 5) and inv[0, 0].item() == 1.0
    assert hard[5].view(3, 4).tolist() == [
        [1, 1, 1, 0],
        [1, 1, 1, 0],
        [1, 1, 1, 0],
    ]  # 3x3 window around (1, 1)
    assert torch.equal(exp2, exp2.T)


def test_key_bias_is_one_minus_m_times_r_with_the_class_token_always_visible() -> None:
    masks = torch.tensor([[1.0, 0.5, 0.0]])
    assert key_bias(masks, -10.0, num_prefix=1).tolist() == [[0.0, 0.0, -5.0, -10.0]]
    assert key_bias(masks, -10.0, num_prefix=0).tolist() == [[0.0, -5.0, -10.0]]


# -------------------------------------------------------------------------------------- regions
def test_region_features_match_reference_and_broadcast_over_the_batch(model) -> None:
    frames = _frames(2, 48, 80)
    regions = torch.zeros(3, 48, 80, dtype=torch.bool)
    regions[0, :, :40] = True  # left half
    regions[1, 10:30, 50:75] = True  # a box not aligned to patches
    regions[2, 30:, :] = True  # bottom strip
    features = _assert_matches_reference(model, frames, regions=regions, stride=8)
    assert features.shape == (2, 3, model.embed_dim)
    per_image = dense(model, frames, regions=regions.unsqueeze(0).expand(2, -1, -1, -1).clone(), stride=8)
    torch.testing.assert_close(per_image.features, features)


def test_a_region_of_one_patch_equals_that_patch_with_a_point_mask(clip_tiny) -> None:
    frames = _frames(1, 48, 80)
    region = torch.zeros(1, 48, 80, dtype=torch.bool)
    region[0, 16:32, 48:64] = True  # exactly patch (1, 3)
    by_region = dense(clip_tiny, frames, regions=region, r=-6.0).features[0, 0]
    by_patch = dense(clip_tiny, frames, mask=MaskSpec("hard", alpha=0.0), r=-6.0).features[0, 1, 3]
    torch.testing.assert_close(by_region, by_patch)


@pytest.mark.parametrize(
    ("regions", "message"),
    [
        (torch.ones(2, 48, 80), r"regions: expected a boolean tensor"),
        (torch.ones(2, 40, 80, dtype=torch.bool), r"regions: expected shape \(R, 48, 80\)"),
        (torch.ones(3, 2, 48, 80, dtype=torch.bool), r"regions: expected shape"),
        (torch.zeros(0, 48, 80, dtype=torch.bool), r"regions: got zero regions"),
        (torch.zeros(2, 48, 80, dtype=torch.bool), r"regions: \(image, region\) pairs \[\[0, 0\]"),
    ],
)
def test_bad_regions_are_rejected(clip_tiny, regions, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        dense(clip_tiny, _frames(1, 48, 80), regions=regions)


# ------------------------------------------------------------------------------------ baselines
@pytest.mark.parametrize("method", ["tokens", "maskclip", "naclip"])
def test_one_pass_baselines_are_text_aligned_unit_vectors(model, method: str) -> None:
    out = dense(model, _frames(2, 48, 80), method=method, stride=8)
    assert out.features.shape == (2, 5, 9, model.embed_dim) and out.text_aligned and out.method == method
    torch.testing.assert_close(out.features.norm(dim=-1), torch.ones(2, 5, 9))
    assert out.layer == len(model.layers)


def test_baselines_differ_from_each_other(model) -> None:
    frames = _frames(1, 48, 80)
    outputs = {m: dense(model, frames, method=m).features for m in ("tokens", "maskclip", "naclip", "masked")}
    names = list(outputs)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert (outputs[a] - outputs[b]).abs().max() > 1e-3, f"{a} and {b} coincide"


def test_tokens_are_the_final_tokens_through_the_head(clip_tiny) -> None:
    frames = _frames(1, 48, 80)
    grid = clip_tiny.embed_tokens(clip_tiny.preprocess(frames))
    hidden = grid.tokens
    for layer in clip_tiny.layers:
        hidden = layer(hidden, None)
    expected = torch.nn.functional.normalize(clip_tiny.project_tokens(hidden)[:, 1:], dim=-1).view(
        1, 3, 5, -1
    )
    torch.testing.assert_close(dense(clip_tiny, frames, method="tokens").features, expected)


@pytest.mark.parametrize("facet", ["query", "key", "value"])
def test_ivit_returns_raw_facets_and_says_they_are_not_text_aligned(model, facet: str) -> None:
    out = dense(model, _frames(1, 48, 80), method="ivit", layer=2, facet=facet)
    assert not out.text_aligned and out.layer == 2
    assert out.features.shape == (1, 3, 5, model.hidden_dim)
    layer = model.layers[1]
    layer_input = model.layers[0](model.embed_tokens(model.preprocess(_frames(1, 48, 80))).tokens, None)
    projection = {
        "query": layer.self_attn.q_proj,
        "key": layer.self_attn.k_proj,
        "value": layer.self_attn.v_proj,
    }
    expected = projection[facet](layer.layer_norm1(layer_input))[:, model.num_prefix :].reshape(1, 3, 5, -1)
    torch.testing.assert_close(out.features, expected)


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"method": "crop"}, r"method: unknown 'crop'; accepted: \['masked', 'tokens'"),
        ({"layer": 0}, r"layer: expected an int in \[1, 4\]"),
        ({"layer": 5}, r"layer: expected an int in \[1, 4\]"),
        ({"layer": True}, r"layer:"),
        ({"layer": 2.0}, r"layer:"),
        ({"r": 0.0}, r"r: expected a finite number < 0"),
        ({"r": 3.0}, r"r: expected a finite number < 0"),
        ({"r": float("nan")}, r"r: expected a finite number < 0"),
        ({"r": -float("inf")}, r"r: expected a finite number < 0"),
        ({"mask": "gauss"}, r"mask.kind: unknown 'gauss'; accepted: \['hard', 'exp2', 'inv'\]"),
        ({"mask": 3}, r"mask: expected a MaskSpec"),
        ({"stride": 3}, r"stride: must be an int dividing the patch size 16"),
        ({"pool_mask": True}, r"pool_mask: 'random:clip-tiny' has a class_token readout"),
        ({"pool_mask": 1}, r"pool_mask: expected a bool"),
        ({"max_batch": 0}, r"max_batch: expected an int >= 1"),
        ({"facet": "key"}, r"facet: only method='ivit' uses it"),
        ({"naclip_sigma": 2.0}, r"naclip_sigma: only method='naclip' uses it"),
        ({"method": "tokens", "r": -5.0}, r"r: only method='masked' uses it"),
        ({"method": "tokens", "mask": "hard"}, r"mask: only method='masked' uses it"),
        (
            {"method": "tokens", "layer": 2},
            r"layer: 'tokens' works on the last block only; accepted: None or 4",
        ),
        ({"method": "naclip", "naclip_sigma": 0.0}, r"naclip_sigma: expected a finite number > 0"),
        ({"method": "naclip", "naclip_sigma": float("nan")}, r"naclip_sigma: expected a finite number > 0"),
        (
            {"method": "ivit", "facet": "keys"},
            r"facet: unknown 'keys'; accepted: \['query', 'key', 'value'\]",
        ),
        ({"method": "ivit", "layer": 9}, r"layer: expected an int in \[1, 4\]"),
        ({"method": "maskclip", "pool_mask": True}, r"pool_mask: only method='masked' uses it"),
        (
            {"regions": torch.ones(1, 48, 80, dtype=torch.bool), "mask": "hard"},
            r"mask: regions carry their own",
        ),
    ],
)
def test_dense_rejects_bad_arguments(clip_tiny, options: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        dense(clip_tiny, _frames(1, 48, 80), **options)


def test_siglip_layer_past_the_encoder_needs_pool_mask(siglip_tiny) -> None:
    with pytest.raises(ValueError, match=r"layer: expected an int in \[1, 4\]"):
        dense(siglip_tiny, _frames(1, 48, 80), layer=5)
    with pytest.raises(ValueError, match=r"layer: expected an int in \[1, 5\] \(5 = pooling head only"):
        dense(siglip_tiny, _frames(1, 48, 80), layer=6, pool_mask=True)


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"alpha": -1.0}, r"mask.alpha: expected a finite number >= 0"),
        ({"alpha": float("nan")}, r"mask.alpha"),
        ({"z": 0.5}, r"mask.z: expected a norm order >= 1"),
        ({"z": float("nan")}, r"mask.z"),
        ({"kind": "box"}, r"mask.kind"),
    ],
)
def test_mask_spec_rejects_bad_values(spec: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        MaskSpec(**spec)


def test_frames_that_do_not_tile_are_rejected_not_cropped(clip_tiny) -> None:
    with pytest.raises(ValueError, match=r"images: frame width 84 does not tile with patch 16 and stride 8"):
        dense(clip_tiny, _frames(1, 48, 84), stride=8)
