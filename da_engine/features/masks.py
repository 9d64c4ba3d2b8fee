"""Key masks m^(j) of the paper and the additive attention bias they become.

A mask row m^(j) in [0, 1]^N says how much each patch contributes to target j (a patch or a region).
It enters attention as the bias `(1 - m^(j)) * r` on every query row's logits (r < 0), the paper's
`G' = Q K^T + (1 - M^(j)) r` with `M^(j) = [m^(j), ..., m^(j)]^T`. Prefix tokens (CLIP's class token)
are keys with m = 1: the class token is where the pooled feature is read, so it always stays visible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

MaskKind = Literal["hard", "exp2", "inv"]
MASK_KINDS: tuple[str, ...] = ("hard", "exp2", "inv")


@dataclass(frozen=True)
class MaskSpec:
    """How patch i contributes to target patch j, from their distance d on the output patch grid.

    - `hard`: 1 if d <= alpha else 0 (a window of radius alpha, in grid cells)
    - `exp2`: 1 / 2^d
    - `inv`: 1 / d, with 1 at d = 0

    d is the z-norm of the grid offset (z >= 1; `math.inf` gives the Chebyshev window), measured in
    cells of the output grid, so with a stride below the patch size neighbours are 1 apart.
    """

    kind: MaskKind = "exp2"
    alpha: float = 1.0
    z: float = 2.0

    def __post_init__(self) -> None:
        if self.kind not in MASK_KINDS:
            raise ValueError(f"mask.kind: unknown {self.kind!r}; accepted: {list(MASK_KINDS)}")
        if not isinstance(self.alpha, int | float) or not math.isfinite(self.alpha) or self.alpha < 0:
            raise ValueError(f"mask.alpha: expected a finite number >= 0 (grid cells), got {self.alpha!r}")
        if not isinstance(self.z, int | float) or math.isnan(self.z) or self.z < 1:
            raise ValueError(f"mask.z: expected a norm order >= 1 (math.inf allowed), got {self.z!r}")


def grid_distances(grid: tuple[int, int], z: float) -> torch.Tensor:
    """(N, N) z-norm distances between the cells of a row-major (H', W') grid."""
    rows, cols = torch.meshgrid(torch.arange(grid[0]), torch.arange(grid[1]), indexing="ij")
    cells = torch.stack([rows.reshape(-1), cols.reshape(-1)], dim=-1).double()
    return torch.cdist(cells, cells, p=z)


def patch_masks(grid: tuple[int, int], spec: MaskSpec) -> torch.Tensor:
    """(N, N) float32 masks, row j = m^(j) over the N patches."""
    distance = grid_distances(grid, spec.z)
    if spec.kind == "hard":
        masks = (distance <= spec.alpha).double()
    elif spec.kind == "exp2":
        masks = torch.pow(2.0, -distance)
    else:
        masks = 1.0 / distance.clamp(min=1.0)  # d is 0 (itself) or >= 1 on the grid: 1/d with 1 at d = 0
    return masks.float()


def region_masks(
    regions: torch.Tensor | np.ndarray,
    batch: int,
    frame: tuple[int, int],
    pixels: tuple[int, int],
    patch_size: int,
    stride: int,
) -> torch.Tensor:
    """Boolean regions (R, H, W) or (B, R, H, W) over the frame -> (B, R, N) soft masks.

    Each entry is the fraction of a patch's pixels that the region covers (patches overlap when the
    stride is below the patch size). `frame` is the caller's frame size, `pixels` the size the model
    sees after any resize; the masks are resized with them (area interpolation).
    """
    if isinstance(regions, np.ndarray):
        regions = torch.from_numpy(np.ascontiguousarray(regions))
    if not isinstance(regions, torch.Tensor) or regions.dtype != torch.bool:
        kind = regions.dtype if isinstance(regions, torch.Tensor) else type(regions).__name__
        raise ValueError(f"regions: expected a boolean tensor or array (R, H, W) or (B, R, H, W), got {kind}")
    if regions.ndim == 3:
        regions = regions.unsqueeze(0).expand(batch, -1, -1, -1)
    if regions.ndim != 4 or regions.shape[0] != batch or tuple(regions.shape[-2:]) != tuple(frame):
        raise ValueError(
            f"regions: expected shape (R, {frame[0]}, {frame[1]}) or ({batch}, R, {frame[0]}, {frame[1]}) "
            f"matching the frames, got {tuple(regions.shape)}"
        )
    if regions.shape[1] == 0:
        raise ValueError("regions: got zero regions; accepted: at least one boolean mask")
    empty = (~regions.flatten(2).any(dim=-1)).nonzero().tolist()
    if empty:
        raise ValueError(f"regions: (image, region) pairs {empty} cover no pixel; every region needs one")
    coverage = regions.float().cpu()
    if tuple(pixels) != tuple(frame):
        coverage = nn.functional.interpolate(coverage, size=pixels, mode="area")
    # The frame tiles exactly (embed_tokens checks it), so every covered pixel lands in some patch.
    return nn.functional.avg_pool2d(coverage, kernel_size=patch_size, stride=stride).flatten(2)


def key_bias(masks: torch.Tensor, r: float, num_prefix: int) -> torch.Tensor:
    """Masks (..., J, N) -> additive key bias (..., J, num_prefix + N) = (1 - m) * r, prefix keys at 0."""
    bias = (1.0 - masks) * r
    return nn.functional.pad(bias, (num_prefix, 0), value=0.0)


def validate_strength(r: float) -> float:
    """r must be a finite negative number (the paper's r in (-inf, 0))."""
    if isinstance(r, bool) or not isinstance(r, int | float) or not math.isfinite(r) or r >= 0:
        raise ValueError(f"r: expected a finite number < 0 (masking strength), got {r!r}")
    return float(r)
