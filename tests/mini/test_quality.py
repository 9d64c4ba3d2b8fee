import numpy as np
import pytest

from da_engine.models.mini.quality import IGNORE, confusion, iou_per_class, mean_iou, resolution_ceiling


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
