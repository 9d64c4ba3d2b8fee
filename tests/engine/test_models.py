"""Backends: HF parity, whole-frame preprocessing, text templates and cache, loading, registry, bad input."""

from __future__ import annotations

import json
import sys
import textwrap

import pytest
import torch
from torch import nn

from da_engine.models import (
    ENSEMBLE_TEMPLATES,
    RANDOM_PRESETS,
    CLIPBackend,
    ModelNotFoundError,
    load_model,
    register_backend,
    registered_backends,
)
from da_engine.models import registry as registry_module

TINY = ["random:clip-tiny", "random:siglip-tiny"]


@pytest.fixture(scope="module", params=TINY)
def model(request: pytest.FixtureRequest):
    return load_model(request.param)


@pytest.fixture(scope="module")
def clip_tiny():
    return load_model("random:clip-tiny")


def _frames(batch: int = 2, height: int = 96, width: int = 160, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------------------- HF parity
@pytest.mark.parametrize("size", [(32, 32), (96, 160)])
def test_encode_image_matches_hf(model, size: tuple[int, int]) -> None:
    frames = _frames(2, *size)
    hf_model, _ = model._checkpoint
    pixel_values = model.preprocess(frames)
    with torch.no_grad():
        expected = hf_model.get_image_features(pixel_values=pixel_values, interpolate_pos_encoding=True)
    expected = nn.functional.normalize(expected.pooler_output, dim=-1)
    torch.testing.assert_close(model.encode_image(frames), expected, atol=1e-5, rtol=0)


def test_encode_text_matches_hf(model) -> None:
    hf_model, tokenizer = model._checkpoint
    prompts = ["a photo of a deer.", "a photo of a traffic cone."]
    siglip = model.family == "siglip"
    encoded = tokenizer(
        prompts, padding="max_length" if siglip else True, max_length=64, truncation=True, return_tensors="pt"
    )
    extra = {} if siglip else {"attention_mask": encoded["attention_mask"]}
    with torch.no_grad():
        expected = hf_model.get_text_features(input_ids=encoded["input_ids"], **extra).pooler_output
    got = model.encode_text(["deer", "traffic cone"], templates=["a photo of a {}."])
    torch.testing.assert_close(got, nn.functional.normalize(expected, dim=-1), atol=1e-5, rtol=0)


def test_random_presets_are_deterministic_and_leave_global_rng_alone() -> None:
    state = torch.random.get_rng_state()
    first, second = load_model("random:clip-tiny"), load_model("random:clip-tiny")
    assert torch.equal(torch.random.get_rng_state(), state)
    for a, b in zip(first.state_dict().values(), second.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_b16_preset_is_vit_b16_sized() -> None:
    preset = RANDOM_PRESETS["clip-b16"]
    assert (preset.vision.width, preset.vision.depth, preset.vision.heads, preset.patch_size) == (
        768,
        12,
        12,
        16,
    )
    assert (preset.text.width, preset.text.depth, preset.embed_dim, preset.image_size) == (512, 12, 512, 224)


# ------------------------------------------------------------------------------------ preprocess
def test_preprocess_keeps_the_whole_frame_and_accepts_uint8_numpy(clip_tiny) -> None:
    frames = _frames(2, 96, 160)
    as_uint8 = (frames * 255).round().to(torch.uint8)
    from_numpy = clip_tiny.preprocess(as_uint8.permute(0, 2, 3, 1).numpy())
    from_float = clip_tiny.preprocess(as_uint8.float() / 255)
    assert from_numpy.shape == (2, 3, 96, 160)  # no centre crop
    torch.testing.assert_close(from_numpy, from_float)
    mean = torch.tensor(clip_tiny.pixel_mean).view(1, 3, 1, 1)
    std = torch.tensor(clip_tiny.pixel_std).view(1, 3, 1, 1)
    torch.testing.assert_close(from_float, (as_uint8.float() / 255 - mean) / std)


def test_preprocess_resizes_only_when_asked(clip_tiny) -> None:
    assert clip_tiny.preprocess(_frames(1, 48, 80), size=(96, 160)).shape == (1, 3, 96, 160)


@pytest.mark.parametrize("stride", [16, 8, 4])
def test_token_grid_follows_stride_on_non_square_frames(clip_tiny, stride: int) -> None:
    grid = clip_tiny.embed_tokens(clip_tiny.preprocess(_frames(1, 96, 160)), stride=stride)
    expected = (1 + (96 - 16) // stride, 1 + (160 - 16) // stride)
    assert grid.grid == expected and grid.stride == stride
    assert grid.tokens.shape == (1, 1 + expected[0] * expected[1], clip_tiny.hidden_dim)


@pytest.mark.parametrize(
    ("images", "message"),
    [
        (torch.zeros(96, 160, 3, dtype=torch.uint8), r"images: uint8 .*batch dimension"),
        (torch.zeros(1, 96, 160, 4, dtype=torch.uint8), r"images: uint8 .*\(B, H, W, 3\)"),
        (torch.zeros(1, 96, 160, 3), r"images: float .*\(B, 3, H, W\)"),
        (torch.full((1, 3, 32, 32), 1.5), r"images: float frames must lie in \[0, 1\]"),
        (torch.full((1, 3, 32, 32), float("nan")), r"images: .*NaN"),
        (torch.zeros(1, 3, 32, 32, dtype=torch.int32), r"images: unsupported dtype"),
        ([[0.0]], r"images: expected a torch.Tensor or numpy.ndarray"),
        (torch.zeros(1, 3, 8, 32), r"images: frame 8x32 is smaller than one 16x16 patch"),
    ],
)
def test_preprocess_rejects_bad_frames(clip_tiny, images, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        clip_tiny.preprocess(images)


@pytest.mark.parametrize("size", [(8, 32), (32,), (32.0, 32), "32x32"])
def test_preprocess_rejects_bad_size(clip_tiny, size) -> None:
    with pytest.raises(ValueError, match=r"size:"):
        clip_tiny.preprocess(_frames(1, 32, 32), size=size)


@pytest.mark.parametrize(
    ("stride", "frame", "message"),
    [
        (5, (96, 160), r"stride: must be an int dividing the patch size 16, one of \[1, 2, 4, 8, 16\]"),
        (0, (96, 160), r"stride:"),
        (32, (96, 160), r"stride:"),
        (True, (96, 160), r"stride:"),
        (16, (100, 160), r"images: frame height 100 does not tile with patch 16 and stride 16"),
        (8, (96, 164), r"images: frame width 164 does not tile"),
    ],
)
def test_embed_tokens_rejects_bad_stride(clip_tiny, stride, frame, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        clip_tiny.embed_tokens(clip_tiny.preprocess(_frames(1, *frame)), stride=stride)


# ------------------------------------------------------------------------------------------ text
def test_text_cache_hits_skip_the_text_tower(model, monkeypatch: pytest.MonkeyPatch) -> None:
    model.text_cache.clear()
    calls: list[list[str]] = []
    original = model.embed_prompts
    monkeypatch.setattr(model, "embed_prompts", lambda prompts: calls.append(prompts) or original(prompts))
    first = model.encode_text(["car", "tree"])
    again = model.encode_text(["tree", "car"])
    assert len(calls) == 1 and model.text_cache.hits == 2 and model.text_cache.misses == 2
    torch.testing.assert_close(again, first.flip(0))
    model.encode_text(["car"], templates=["a dashcam photo of a {}."])  # new template: a miss
    assert len(calls) == 2 and calls[1] == ["a dashcam photo of a car."]
    assert len(model.text_cache) == 3


def test_template_ensemble_averages_normalised_prompts(model) -> None:
    templates = list(ENSEMBLE_TEMPLATES[:3])
    ensemble = model.encode_text(["deer", "house"], templates=templates)
    singles = torch.stack([model.encode_text(["deer", "house"], templates=[t]) for t in templates])
    expected = nn.functional.normalize(singles.mean(dim=0), dim=-1)
    torch.testing.assert_close(ensemble, expected)
    assert torch.allclose(ensemble.norm(dim=-1), torch.ones(2))
    assert not torch.allclose(ensemble, singles[0], atol=1e-3)  # the ensemble really mixes templates


def test_model_level_templates_are_configurable() -> None:
    model = load_model("random:clip-tiny", templates=["{}"])
    torch.testing.assert_close(model.encode_text(["deer"]), model.encode_text(["deer"], templates=["{}"]))
    assert model.templates == ("{}",)


@pytest.mark.parametrize(
    ("texts", "message"),
    [
        ([], r"texts: expected a non-empty list"),
        ("car", r"texts: expected a non-empty list"),
        (["car", "car"], r"texts: duplicate concepts \['car'\]"),
        (["car", " "], r"texts: every concept must be a non-blank string"),
        (["car", 3], r"texts: every concept"),
    ],
)
def test_encode_text_rejects_bad_concepts(clip_tiny, texts, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        clip_tiny.encode_text(texts)


@pytest.mark.parametrize("templates", [[], "a photo of a {}", ["a photo"], ["{} and {}"], ["a {}.", "a {}."]])
def test_encode_text_rejects_bad_templates(clip_tiny, templates) -> None:
    with pytest.raises(ValueError, match=r"templates:"):
        clip_tiny.encode_text(["car"], templates=templates)


class _FixedText(nn.Module):
    """A stand-in text tower (what `mini` plugs into CLIPBackend)."""

    def __init__(self, embed_dim: int) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.table = nn.Embedding(1000, embed_dim)

    def forward(self, prompts: list[str]) -> torch.Tensor:
        return self.table(torch.tensor([len(p) for p in prompts]))


def test_clip_backend_accepts_any_text_encoder(clip_tiny) -> None:
    vision, projection = clip_tiny.vision_model, clip_tiny.visual_projection
    custom = CLIPBackend(vision, projection, _FixedText(clip_tiny.embed_dim), model_id="custom")
    expected = nn.functional.normalize(
        custom.text_encoder.table(torch.tensor([len("a photo of a ox.")])), dim=-1
    )
    torch.testing.assert_close(custom.encode_text(["ox"]), expected)
    torch.testing.assert_close(custom.encode_image(_frames(1)), clip_tiny.encode_image(_frames(1)))
    with pytest.raises(ValueError, match=r"text_encoder: output dimension 7 differs"):
        CLIPBackend(vision, projection, _FixedText(7), model_id="bad")
    with pytest.raises(ValueError, match=r"pixel_std: expected three finite positive floats"):
        CLIPBackend(vision, projection, _FixedText(clip_tiny.embed_dim), "bad", pixel_std=(0.5, 0.0, 0.5))


# -------------------------------------------------------------------------------- heads / tokens
def test_siglip_project_tokens_is_the_head_attending_to_one_token() -> None:
    siglip = load_model("random:siglip-tiny")
    hidden = siglip.embed_tokens(siglip.preprocess(_frames(1, 32, 48))).tokens
    per_token = siglip.project_tokens(hidden)
    for token in range(hidden.shape[1]):
        one_hot_bias = torch.full((1, hidden.shape[1]), -1e9)
        one_hot_bias[0, token] = 0.0
        torch.testing.assert_close(
            siglip.head(hidden, pool_bias=one_hot_bias)[0], per_token[0, token], atol=1e-5, rtol=0
        )
    torch.testing.assert_close(
        siglip.head(hidden, pool_bias=torch.zeros(1, hidden.shape[1])), siglip.head(hidden)
    )


def test_clip_head_rejects_a_pool_bias(clip_tiny) -> None:
    hidden = torch.zeros(1, 3, clip_tiny.hidden_dim)
    with pytest.raises(ValueError, match=r"pool_bias: CLIP reads its class token"):
        clip_tiny.head(hidden, pool_bias=torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"pool_bias: .*class_token readout"):
        clip_tiny.head_many(hidden, torch.zeros(1, 2, 3))


# --------------------------------------------------------------------------------------- loading
@pytest.mark.parametrize("model_id", TINY)
def test_save_and_load_back_from_a_local_directory(tmp_path, model_id: str) -> None:
    original = load_model(model_id)
    original.save_pretrained(tmp_path)
    family = original.family
    frames = _frames(1, 48, 64)
    for loaded_id in (f"{family}:{tmp_path}", str(tmp_path)):
        loaded = load_model(loaded_id)
        assert type(loaded) is type(original) and loaded.model_id == loaded_id
        torch.testing.assert_close(loaded.encode_image(frames), original.encode_image(frames))
        torch.testing.assert_close(
            loaded.encode_text(["deer", "cone"]), original.encode_text(["deer", "cone"])
        )


def test_pixel_statistics_come_from_the_checkpoint(tmp_path, clip_tiny) -> None:
    clip_tiny.save_pretrained(tmp_path)
    config = json.loads((tmp_path / "preprocessor_config.json").read_text())
    config.update(image_mean=[0.1, 0.2, 0.3], image_std=[0.4, 0.5, 0.6])
    (tmp_path / "preprocessor_config.json").write_text(json.dumps(config))
    loaded = load_model(f"clip:{tmp_path}")
    assert loaded.pixel_mean == pytest.approx((0.1, 0.2, 0.3)) and loaded.pixel_std == pytest.approx(
        (0.4, 0.5, 0.6)
    )


def test_load_model_casts_dtype() -> None:
    model = load_model("random:clip-tiny", dtype=torch.float64)
    assert next(model.parameters()).dtype == torch.float64
    assert model.encode_image(_frames(1, 32, 32)).shape == (1, model.embed_dim)


def test_bad_model_ids_raise_model_not_found(tmp_path, clip_tiny) -> None:
    (tmp_path / "no_weights").mkdir()
    (tmp_path / "no_weights" / "config.json").write_text('{"model_type": "clip"}')
    (tmp_path / "no_config").mkdir()
    clip_dir = tmp_path / "clip"
    clip_tiny.save_pretrained(clip_dir)
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text('{"model_type": "bert"}')
    (other / "model.safetensors").write_text("")
    cases = {
        "no-such-model": r"model_id: unknown model 'no-such-model'; accepted: 'random:clip-b16'",
        "random:clip-huge": r"model_id: unknown random preset 'clip-huge'; accepted: \['random:clip-b16'",
        "clip:": r"names no checkpoint",
        f"clip:{tmp_path / 'missing'}": r"does not exist",
        f"clip:{tmp_path / 'no_weights'}": r"has no weights; expected one of \['model.safetensors'",
        f"clip:{tmp_path / 'no_config'}": r"has no config.json",
        f"siglip:{clip_dir}": r"asks for siglip but .* holds clip",
        str(other): r"holds model_type 'bert'; accepted: \['clip', 'siglip'\]",
        "": r"model_id: expected a non-empty string",
    }
    for model_id, message in cases.items():
        with pytest.raises(ModelNotFoundError, match=message):
            load_model(model_id)
    with pytest.raises(ValueError, match=r"dtype: expected a floating torch.dtype"):
        load_model("random:clip-tiny", dtype=torch.int64)


def test_unreachable_hub_id_raises_model_not_found(monkeypatch: pytest.MonkeyPatch) -> None:
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(ModelNotFoundError, match=r"could not fetch hub checkpoint 'nobody/no-such-clip'"):
        load_model("clip:nobody/no-such-clip")


# -------------------------------------------------------------------------------------- registry
@pytest.fixture
def clean_registry(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(registry_module, "_REGISTRY", dict(registry_module._REGISTRY))
    return registry_module


def test_register_backend_routes_prefix_and_spec(clean_registry, clip_tiny) -> None:
    seen: list[tuple[str, torch.device, torch.dtype]] = []

    def factory(spec: str, device: torch.device, dtype: torch.dtype):
        seen.append((spec, device, dtype))
        return clip_tiny

    register_backend("toy", factory)
    register_backend("toy", factory)  # the same factory again is a no-op
    assert load_model("toy:small") is clip_tiny and load_model("toy") is clip_tiny
    assert [spec for spec, _, _ in seen] == ["small", ""] and "toy" in registered_backends()
    with pytest.raises(ValueError, match=r"prefix: 'toy' is already registered; pass replace=True"):
        register_backend("toy", lambda spec, device, dtype: clip_tiny)
    register_backend("toy", lambda spec, device, dtype: clip_tiny, replace=True)
    with pytest.raises(ValueError, match=r"prefix: 'clip' is built in"):
        register_backend("clip", factory)
    with pytest.raises(ValueError, match=r"prefix: expected an identifier"):
        register_backend("bad:prefix", factory)
    with pytest.raises(ValueError, match=r"factory: expected a callable"):
        register_backend("toy2", "not callable")  # type: ignore[arg-type]


def test_plugin_prefix_is_imported_on_first_use(clean_registry, monkeypatch, tmp_path) -> None:
    (tmp_path / "toy_plugin.py").write_text(
        textwrap.dedent(
            """
            from da_engine.models import load_model, register_backend

            register_backend("plug", lambda spec, device, dtype: load_model("random:clip-tiny"))
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(clean_registry._PLUGIN_MODULES, "plug", "toy_plugin")
    monkeypatch.delitem(sys.modules, "toy_plugin", raising=False)
    assert load_model("plug").model_id == "random:clip-tiny"


def test_mini_package_registers_itself_on_import() -> None:
    pytest.importorskip("da_engine.models.mini")
    assert "mini" in registered_backends()
