import numpy as np
import pytest
import torch

from da_engine.models.mini.quality import (
    IGNORE,
    confusion,
    iou_per_class,
    mean_iou,
    resolution_ceiling,
    zero_shot_accuracy,
    zero_shot_predictions,
)


def test_miou_ignores_unlabelled_pixels_and_absent_classes() -> None:
    labels = np.array([[[0, 0, 1, IGNORE]]], dtype=np.uint8)
    predicted = np.array([[[0, 1, 1, 2]]], dtype=np.uint8)
    matrix = confusion(labels, predicted, num_classes=4)
    assert matrix.sum() == 3  # the unlabelled pixel counts nowhere
    iou = iou_per_class(matrix)
    assert iou[0] == pytest.approx(1 / 2) and iou[1] == pytest.approx(1 / 2)
    assert np.isnan(iou[2]) and np.isnan(iou[3])  # only predicted on an unlabelled pixel, or never
    assert mean_iou(matrix) == pytest.approx(1 / 2)  # both left out of the mean


def test_resolution_ceiling_is_exact_for_patch_aligned_labels_and_grows_with_density() -> None:
    blocks = np.kron(np.array([[0, 1, 2, 3, 0]]), np.ones((16, 16), dtype=np.int64)).astype(np.uint8)
    assert resolution_ceiling(blocks[None], 4, patch=16, stride=16) == pytest.approx(1.0)
    lines = np.zeros((1, 48, 64), dtype=np.uint8)
    lines[:, :, 30:33] = 1  # a 3-pixel marking: thinner than a stride-16 cell
    coarse, fine = (resolution_ceiling(lines, 2, patch=16, stride=s) for s in (16, 4))
    assert coarse < 0.75 and fine > coarse


class _TwoWordModel:
    """Frames whose mean red exceeds blue embed as "warm", the rest as "cold"; prompts embed as one-hots."""

    def encode_text(self, prompts: list[str], templates: list[str]) -> torch.Tensor:
        assert templates == ["{}"]  # zero-shot prompts are used verbatim
        return torch.tensor([[1.0, 0.0] if "warm" in p else [0.0, 1.0] for p in prompts])

    def encode_image(self, frames: np.ndarray) -> torch.Tensor:
        red, blue = frames[..., 0].mean((1, 2)), frames[..., 2].mean((1, 2))
        return torch.tensor(np.stack([red > blue, red <= blue], 1).astype(np.float32))


def test_zero_shot_predicts_the_nearest_prompt_per_frame_across_batches() -> None:
    frames = np.zeros((5, 4, 4, 3), dtype=np.uint8)
    frames[[0, 3], ..., 0] = 200  # warm
    frames[[1, 2, 4], ..., 2] = 200  # cold
    prompts = ["a cold scene", "a warm scene"]
    predicted = zero_shot_predictions(_TwoWordModel(), frames, prompts, batch_size=2)  # type: ignore[arg-type]
    np.testing.assert_array_equal(predicted, [1, 0, 0, 1, 0])
    truth = [1, 0, 0, 0, 0]  # one wrong
    accuracy = zero_shot_accuracy(_TwoWordModel(), frames, truth, prompts, batch_size=2)  # type: ignore[arg-type]
    assert accuracy == pytest.approx(4 / 5)
