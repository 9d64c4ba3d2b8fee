"""Featurizers: frame validation, the mask-based (MF) painting, method -> featurizer mapping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from da_engine.policy.featurizers import (
    MFFeaturizer,
    PixelFeaturizer,
    build_featurizer,
    featurizer_from_config,
)


class MeanColourModel:
    """Embeds a crop as its normalised mean colour: segment vectors we can predict."""

    model_id = "fake:colour"
    patch_size = 4

    def __init__(self) -> None:
        self.crop_shapes: list[tuple[int, ...]] = []

    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        self.crop_shapes.append(tuple(images.shape))
        return torch.nn.functional.normalize(images.float().mean((1, 2)) + 1e-3, dim=-1)


def _two_colour_frames() -> np.ndarray:
    frames = np.zeros((2, 8, 16, 3), dtype=np.uint8)
    frames[:, :, :8, 0] = 230  # left half red
    frames[:, :, 8:, 2] = 230  # right half blue
    return frames


@pytest.mark.parametrize("segmenter", ["slic", "felzenszwalb"])
def test_mf_paints_each_segment_with_its_crop_embedding(segmenter: str) -> None:
    model = MeanColourModel()
    grid = MFFeaturizer(model, segmenter=segmenter, n_segments=2)(_two_colour_frames())
    assert grid.shape == (2, 2, 4, 3)  # one cell per 4x4 patch
    red, blue = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0])
    torch.testing.assert_close(grid[:, :, :2], red.expand(2, 2, 2, 3), atol=0.01, rtol=0)
    torch.testing.assert_close(grid[:, :, 2:], blue.expand(2, 2, 2, 3), atol=0.01, rtol=0)
    assert all(shape[1:] == (16, 16, 3) for shape in model.crop_shapes)  # crops at 4 * patch size


def test_mf_config_round_trips_with_the_same_model() -> None:
    model = MeanColourModel()
    featurizer = MFFeaturizer(model, n_segments=5)
    rebuilt = featurizer_from_config(featurizer.to_config(), model)
    assert rebuilt.to_config() == featurizer.to_config() and rebuilt.text_aligned


def test_config_for_another_model_is_refused() -> None:
    config = MFFeaturizer(MeanColourModel()).to_config() | {"model_id": "mini"}
    with pytest.raises(ValueError, match="model must be 'mini'"):
        featurizer_from_config(config, MeanColourModel())


def test_frames_must_be_uint8_rgb() -> None:
    with pytest.raises(ValueError, match="uint8"):
        PixelFeaturizer()(np.zeros((1, 8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        PixelFeaturizer()(np.zeros((8, 8, 3), dtype=np.uint8))


@pytest.mark.parametrize(
    ("method", "model", "match"),
    [("clip", None, "method must be one of"), ("ours", None, "needs a vision-language model")],
)
def test_build_featurizer_errors(method: str, model: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build_featurizer(method, model)


def test_mf_options_are_validated() -> None:
    with pytest.raises(ValueError, match="segmenter"):
        MFFeaturizer(MeanColourModel(), segmenter="watershed")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="multiple of cell"):
        MFFeaturizer(MeanColourModel())(np.zeros((1, 6, 8, 3), dtype=np.uint8))


@pytest.fixture(scope="module")
def clip_tiny():
    from da_engine.models import load_model

    return load_model("random:clip-tiny")


@pytest.mark.parametrize(("method", "aligned"), [("ours", True), ("ivit", False)])
def test_fm_featurizer_gives_the_patch_grid(clip_tiny, method: str, aligned: bool) -> None:
    featurizer = build_featurizer(method, clip_tiny)
    grid = featurizer.featurize(np.zeros((3, 32, 48, 3), dtype=np.uint8), batch_size=2)
    assert grid.shape[:3] == (3, 2, 3) and grid.dtype == torch.float16
    assert featurizer.text_aligned is aligned and featurizer.method == method
    rebuilt = featurizer_from_config(featurizer.to_config())  # loads the model by id
    assert rebuilt.to_config() == featurizer.to_config()


def test_fovea_stacks_the_zoomed_crops_patches_under_the_frames(clip_tiny) -> None:
    frames = np.random.default_rng(0).integers(0, 255, (2, 32, 48, 3), dtype=np.uint8)
    plain = build_featurizer("ours", clip_tiny)
    foveated = build_featurizer("ours", clip_tiny, fovea=(8, 12, 16, 24), fovea_zoom=2)
    grid = foveated(frames)
    assert grid.shape[:3] == (2, 4, 3)  # 2x3 patches of the frame, then 2x3 of the 32x48 zoomed crop
    torch.testing.assert_close(grid[:, :2], plain(frames))
    crop = torch.from_numpy(frames[:, 8:24, 12:36]).permute(0, 3, 1, 2).float()
    zoomed = torch.nn.functional.interpolate(crop, scale_factor=2, mode="bilinear").round().to(torch.uint8)
    torch.testing.assert_close(grid[:, 2:], plain(zoomed.permute(0, 2, 3, 1)))
    rebuilt = featurizer_from_config(foveated.to_config(), clip_tiny)
    torch.testing.assert_close(rebuilt(frames), grid)
    with pytest.raises(ValueError, match="zoomed width"):
        build_featurizer("ours", clip_tiny, fovea=(8, 12, 16, 20))(frames)
    with pytest.raises(ValueError, match="fovea must be"):
        build_featurizer("ours", clip_tiny, fovea=(8, 12, 0, 24))
