"""Zero-shot quality measures of a vision-language model on labelled frames.

Shared by the training loop's validation and `bench.dense_quality`: dense segmentation by nearest
class prompt (upsampled to the label resolution), the dataset-level confusion-matrix mIoU (ignore
unlabelled, nanmean over classes), and image-level zero-shot attribute accuracy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from da_engine.features import dense
from da_engine.models.base import VisionLanguageModel
from da_engine.models.mini.vocab import CLASS_PHRASES

IGNORE = 255


def class_names(classes: Sequence[str]) -> list[str]:
    """The canonical query word of each world class (lane_marking -> "lane marking", shoulder -> "road
    shoulder": the bare word would mean a body part); fixed before any evaluation."""
    return [CLASS_PHRASES[c][0] for c in classes]


def upsample_logits(logits: torch.Tensor, patch: int, stride: int, size: tuple[int, int]) -> torch.Tensor:
    """(B, C, H', W') per-patch scores -> (B, C, H, W), bilinear between patch centres.

    Patch (i, j) is centred at pixel (i * stride + patch / 2, j * stride + patch / 2); pixels beyond
    the outermost centres take the border value.
    """
    grid_h, grid_w = logits.shape[-2:]
    coords = []
    for pixels, cells in zip(size, (grid_h, grid_w), strict=True):
        pos = (torch.arange(pixels, dtype=torch.float32) + 0.5 - patch / 2) / stride
        coords.append(2 * pos / max(cells - 1, 1) - 1 if cells > 1 else torch.zeros(pixels))
    ys, xs = torch.meshgrid(coords[0], coords[1], indexing="ij")
    sample = torch.stack([xs, ys], dim=-1).expand(logits.shape[0], -1, -1, -1).to(logits)
    return nn.functional.grid_sample(
        logits, sample, mode="bilinear", padding_mode="border", align_corners=True
    )


@torch.inference_mode()
def segment_many(
    model: VisionLanguageModel,
    frames: np.ndarray | torch.Tensor,
    banks: list[torch.Tensor],
    batch_size: int = 32,
    **dense_args: Any,
) -> list[np.ndarray]:
    """One dense pass, several vocabularies: per bank (C, D), (N, H, W) uint8 argmax class ids.

    Patch scores are upsampled to the frame size (`upsample_logits`) before the argmax.
    """
    height, width = frames.shape[1:3]
    out: list[list[np.ndarray]] = [[] for _ in banks]
    for start in range(0, len(frames), batch_size):
        feats = dense(model, frames[start : start + batch_size], **dense_args)
        for predictions, text in zip(out, banks, strict=True):
            logits = torch.einsum("bhwd,cd->bchw", feats.features, text.to(feats.features))
            full = upsample_logits(logits, model.patch_size, feats.stride, (height, width))
            predictions.append(full.argmax(1).to(torch.uint8).numpy())
    return [np.concatenate(p) for p in out]


def segment(
    model: VisionLanguageModel,
    frames: np.ndarray | torch.Tensor,
    text: torch.Tensor,
    batch_size: int = 32,
    **dense_args: Any,
) -> np.ndarray:
    """(N, H, W, 3) uint8 frames -> (N, H, W) uint8 predicted class ids (argmax over `text` (C, D))."""
    return segment_many(model, frames, [text], batch_size, **dense_args)[0]


def confusion(labels: np.ndarray, predicted: np.ndarray, num_classes: int) -> np.ndarray:
    """(C, C) int64 counts [true, predicted] over labelled pixels (label 255 ignored)."""
    keep = labels != IGNORE
    true, pred = labels[keep].astype(np.int64), predicted[keep].astype(np.int64)
    if true.size and (true.max() >= num_classes or pred.max() >= num_classes):
        raise ValueError(f"labels and predictions must be class ids < {num_classes} (or {IGNORE})")
    return np.bincount(true * num_classes + pred, minlength=num_classes**2).reshape(num_classes, num_classes)


def iou_per_class(matrix: np.ndarray) -> np.ndarray:
    """IoU per class from a confusion matrix; NaN where a class is neither present nor predicted."""
    hits = np.diag(matrix).astype(np.float64)
    union = matrix.sum(0) + matrix.sum(1) - hits
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, hits / union, np.nan)


def mean_iou(matrix: np.ndarray) -> float:
    return float(np.nanmean(iou_per_class(matrix)))


@torch.inference_mode()
def zero_shot_predictions(
    model: VisionLanguageModel, frames: np.ndarray | torch.Tensor, prompts: list[str], batch_size: int = 64
) -> np.ndarray:
    """(N,) index of the prompt each frame's whole-frame embedding is nearest to."""
    text = model.encode_text(prompts, templates=["{}"])
    images = torch.cat(
        [model.encode_image(frames[i : i + batch_size]) for i in range(0, len(frames), batch_size)]
    )
    return (images.float() @ text.float().T).argmax(1).numpy()


def zero_shot_accuracy(
    model: VisionLanguageModel,
    frames: np.ndarray | torch.Tensor,
    truth: Sequence[int],
    prompts: list[str],
    batch_size: int = 64,
) -> float:
    """Share of frames whose whole-frame embedding is nearest the prompt of their true value."""
    predicted = zero_shot_predictions(model, frames, prompts, batch_size)
    return float(np.mean(predicted == np.asarray(truth)))


def label_shares(labels: np.ndarray, num_classes: int, patch: int, stride: int) -> torch.Tensor:
    """(B, H, W) class ids -> (B, H', W', C) class shares in each patch's central stride x stride cell.

    The cells tile the frame between the outermost patch centres, so they are exactly the pixels a
    patch's prediction stands for after `upsample_logits` (at stride = patch: the whole patch).
    Unlabelled pixels (ids >= num_classes, e.g. 255) count for no class, so a cell's shares sum to
    its labelled fraction.
    """
    if patch % stride or (patch - stride) % 2:
        raise ValueError(f"stride must divide the patch size {patch} with an even remainder, got {stride}")
    margin = (patch - stride) // 2
    block = torch.from_numpy(np.ascontiguousarray(labels).astype(np.int64))
    block = block[:, margin : block.shape[1] - margin, margin : block.shape[2] - margin]
    onehot = nn.functional.one_hot(block.clamp(max=num_classes), num_classes + 1)[..., :num_classes].float()
    return nn.functional.avg_pool2d(onehot.permute(0, 3, 1, 2), stride, stride).permute(0, 2, 3, 1)


def resolution_ceiling(labels: np.ndarray, num_classes: int, patch: int, stride: int) -> float:
    """mIoU of an oracle that scores every class by its true share of each patch's central cell.

    The best any per-patch prediction at this stride can reach after `upsample_logits`: what is lost
    is only what is smaller than a cell (thin markings, distant cones).
    """
    shares = label_shares(labels, num_classes, patch, stride).permute(0, 3, 1, 2)
    predicted = upsample_logits(shares, patch, stride, labels.shape[1:3]).argmax(1).to(torch.uint8).numpy()
    return mean_iou(confusion(labels, predicted, num_classes))
