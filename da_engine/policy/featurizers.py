"""Featurizers: camera frames (B, H, W, 3) uint8 -> the grid a policy reads (B, H', W', D).

One featurizer per method of the paper's comparison:

| method  | featurizer        | what the policy sees                                      | text |
|---------|-------------------|-----------------------------------------------------------|------|
| `ours`  | `FMFeaturizer`    | masked-attention patch features (`dense(method="masked")`) | yes  |
| `ivit`  | `FMFeaturizer`    | intermediate ViT tokens of the same backbone (`"ivit"`)    | no   |
| `mf`    | `MFFeaturizer`    | unsupervised segments, each painted with its crop's vector | yes  |
| `no_fm` | `PixelFeaturizer` | raw pixels (the policy's CNN stem learns from scratch)     | no   |

("text": the grid is text-aligned, i.e. lives in the model's joint image-text space.)

The latent transform of `da_engine.latent` acts between featurizer and policy, and only on
text-aligned grids: swapping in text features is meaningless in a space text does not live in.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
import torch
import torch.nn.functional as F

from da_engine.features import dense

if TYPE_CHECKING:
    from da_engine.models.base import VisionLanguageModel

METHODS = ("ours", "no_fm", "ivit", "mf")
Segmenter = Literal["slic", "felzenszwalb"]


class LatentTransform(Protocol):
    """A `da_engine.latent` transform: (B, H', W', D) -> same shape; randomness from ``generator``."""

    def __call__(self, features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor: ...


def apply_latent(
    transform: LatentTransform | None,
    features: torch.Tensor,
    text_aligned: bool,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """The hook between featurizer and policy; refuses grids text does not live in."""
    if transform is None:
        return features
    if not text_aligned:
        raise ValueError("latent_transform needs text-aligned features (methods ours, mf); these are not")
    out = transform(features, generator=generator)
    if out.shape != features.shape:
        raise ValueError(
            f"latent_transform must keep the feature shape {tuple(features.shape)}, "
            f"returned {tuple(out.shape)}"
        )
    return out


def as_frames(frames: torch.Tensor | np.ndarray) -> torch.Tensor:
    """Validate camera frames: uint8 (B, H, W, 3), as a torch tensor (no copy for numpy input)."""
    tensor = torch.from_numpy(np.ascontiguousarray(frames)) if isinstance(frames, np.ndarray) else frames
    if tensor.dtype != torch.uint8 or tensor.ndim != 4 or tensor.shape[-1] != 3:
        raise ValueError(
            f"frames must be uint8 of shape (B, H, W, 3), got {tensor.dtype} {tuple(tensor.shape)}"
        )
    return tensor


class Featurizer(ABC):
    """Frames -> policy input grid. ``cache_dtype`` is how a feature cache stores its output."""

    method: str
    text_aligned: bool
    cache_dtype: torch.dtype = torch.float16

    @abstractmethod
    def __call__(self, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, H', W', D)."""

    @abstractmethod
    def to_config(self) -> dict[str, Any]:
        """JSON-able description; `featurizer_from_config` rebuilds an equal featurizer from it."""

    def featurize(self, frames: torch.Tensor | np.ndarray, batch_size: int = 64) -> torch.Tensor:
        """Chunked call over many frames, cast to ``cache_dtype`` (used to build feature caches)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        frames = as_frames(frames)
        chunks = [
            self(frames[i : i + batch_size]).to(self.cache_dtype) for i in range(0, len(frames), batch_size)
        ]
        return torch.cat(chunks)


class PixelFeaturizer(Featurizer):
    """The no-foundation-model baseline: the frame itself, left to the policy's CNN stem."""

    method = "no_fm"
    text_aligned = False
    cache_dtype = torch.uint8

    def __call__(self, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        return as_frames(frames)

    def to_config(self) -> dict[str, Any]:
        return {"kind": "pixels"}


class FMFeaturizer(Featurizer):
    """Dense patch features of a vision-language model via `da_engine.features.dense`.

    ``dense_options`` go to `dense` as given (``layer``, ``stride``, ``mask``, ``r``, ``facet``, ...).

    ``fovea`` (top, left, height, width) adds a zoomed second view of that part of the frame, like a
    tele camera beside the wide one: the crop is upsampled ``fovea_zoom`` times, featurized the same
    way, and its rows of patches are stacked under the frame's (so the crop's width times the zoom
    must equal the frame's width). It exists because an obstacle where the expert starts to swerve
    (about 20 m ahead) covers some 5x5 pixels of a 96x160 frame: a tenth of one 16x16 patch, too
    little for `mini`'s patch feature to carry; zoomed twice it fills 40 % of one. The shipped `ours`
    reads the frame plus a fovea on the band around the horizon (see docs/policy/README.md).
    """

    def __init__(
        self,
        model: VisionLanguageModel,
        method: str = "masked",
        fovea: tuple[int, int, int, int] | list[int] | None = None,
        fovea_zoom: int = 2,
        **dense_options: Any,
    ) -> None:
        self.model = model
        self.dense_method = method
        self.dense_kwargs: dict[str, Any] = {k: v for k, v in dense_options.items() if v is not None}
        self.method = {"masked": "ours", "ivit": "ivit"}.get(method, method)
        # Known up front from the dense method so callers can check before running a frame.
        self.text_aligned = method != "ivit"
        if fovea is not None and (len(fovea) != 4 or min(fovea) < 0 or min(fovea[2:]) < 1 or fovea_zoom < 1):
            raise ValueError(
                f"fovea must be (top, left, height, width) with height, width >= 1 and fovea_zoom >= 1, "
                f"got {fovea}, {fovea_zoom}"
            )
        self.fovea = tuple(int(v) for v in fovea) if fovea is not None else None
        self.fovea_zoom = int(fovea_zoom)

    def _dense(self, frames: torch.Tensor) -> torch.Tensor:
        out = dense(self.model, frames, method=self.dense_method, **self.dense_kwargs)
        self.text_aligned = bool(out.text_aligned)
        return out.features.float()

    def _zoomed_fovea(self, frames: torch.Tensor) -> torch.Tensor:
        assert self.fovea is not None
        top, left, height, width = self.fovea
        if (
            top + height > frames.shape[1]
            or left + width > frames.shape[2]
            or width * self.fovea_zoom != frames.shape[2]
        ):
            raise ValueError(
                f"fovea {self.fovea} x{self.fovea_zoom} must lie inside the frame "
                f"({frames.shape[1]}x{frames.shape[2]}) and its zoomed width equal the frame's width"
            )
        crop = frames[:, top : top + height, left : left + width].permute(0, 3, 1, 2).float()
        zoomed = F.interpolate(crop, scale_factor=self.fovea_zoom, mode="bilinear", align_corners=False)
        return zoomed.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)

    @torch.inference_mode()
    def __call__(self, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        frames = as_frames(frames)
        grid = self._dense(frames)
        if self.fovea is None:
            return grid
        return torch.cat([grid, self._dense(self._zoomed_fovea(frames))], dim=1)

    def to_config(self) -> dict[str, Any]:
        fovea = {"fovea": list(self.fovea), "fovea_zoom": self.fovea_zoom} if self.fovea is not None else {}
        return {
            "kind": "fm",
            "model_id": self.model.model_id,
            "method": self.dense_method,
            **self.dense_kwargs,
            **fovea,
        }


class MFFeaturizer(Featurizer):
    """Mask-based baseline: segment, embed each segment's crop with the model, paint it over the segment.

    The painted per-pixel map is averaged over each patch-size cell so the policy reads the same
    (H/ps, W/ps) grid as `ours`. Segments come from an off-the-shelf unsupervised segmenter
    (scikit-image SLIC or Felzenszwalb); a crop is the segment's bounding box with the pixels outside
    the segment set to the crop's mean colour, resized to ``crop_size``.
    """

    method = "mf"
    text_aligned = True

    def __init__(
        self,
        model: VisionLanguageModel,
        segmenter: Segmenter = "slic",
        n_segments: int = 24,
        crop_size: int | None = None,
        cell: int | None = None,
    ) -> None:
        if segmenter not in ("slic", "felzenszwalb"):
            raise ValueError(f"segmenter must be 'slic' or 'felzenszwalb', got {segmenter!r}")
        if n_segments < 1:
            raise ValueError(f"n_segments must be >= 1, got {n_segments}")
        self.model = model
        self.segmenter = segmenter
        self.n_segments = n_segments
        self.crop_size = crop_size or 4 * model.patch_size
        self.cell = cell or model.patch_size

    def segment(self, frame: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (H, W) int segment ids 0..S-1."""
        from skimage.segmentation import felzenszwalb, slic

        if self.segmenter == "slic":
            labels = slic(frame, n_segments=self.n_segments, compactness=10.0, start_label=0)
        else:
            scale = frame.shape[0] * frame.shape[1] / self.n_segments
            labels = felzenszwalb(frame, scale=scale, sigma=0.8, min_size=max(16, int(scale) // 4))
        _, dense_ids = np.unique(labels, return_inverse=True)
        return dense_ids.reshape(labels.shape)

    def _crops(self, frame: torch.Tensor, labels: torch.Tensor, count: int) -> torch.Tensor:
        crops = []
        for segment in range(count):
            inside = labels == segment
            rows, cols = torch.nonzero(inside.any(1)).flatten(), torch.nonzero(inside.any(0)).flatten()
            r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
            box = frame[r0:r1, c0:c1].float()
            keep = inside[r0:r1, c0:c1, None]
            mean = box[keep.expand_as(box)].view(-1, 3).mean(0)
            box = torch.where(keep, box, mean)
            crops.append(
                F.interpolate(box.permute(2, 0, 1)[None], size=(self.crop_size,) * 2, mode="bilinear")
            )
        return torch.cat(crops).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)

    @torch.inference_mode()
    def __call__(self, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        frames = as_frames(frames)
        _, height, width, _ = frames.shape
        if height % self.cell or width % self.cell:
            raise ValueError(f"frame size {height}x{width} must be a multiple of cell={self.cell}")
        labels = [torch.from_numpy(self.segment(frame.numpy())) for frame in frames]
        counts = [int(lab.max()) + 1 for lab in labels]
        crops = torch.cat([self._crops(f, lab, n) for f, lab, n in zip(frames, labels, counts, strict=True)])
        embeddings = self.model.encode_image(crops).float().split(counts)
        grids = []
        for lab, emb, count in zip(labels, embeddings, counts, strict=True):
            # Fraction of each cell covered by each segment, times the segment vectors = the painted map
            # averaged per cell, without materialising the (H, W, D) map.
            onehot = F.one_hot(lab, count).float().permute(2, 0, 1)[None]
            coverage = F.avg_pool2d(onehot, self.cell)[0]  # (S, H', W')
            grids.append(torch.einsum("shw,sd->hwd", coverage, emb))
        return torch.stack(grids)

    def to_config(self) -> dict[str, Any]:
        return {
            "kind": "mf",
            "model_id": self.model.model_id,
            "segmenter": self.segmenter,
            "n_segments": self.n_segments,
            "crop_size": self.crop_size,
            "cell": self.cell,
        }


def build_featurizer(method: str, model: VisionLanguageModel | None = None, **options: Any) -> Featurizer:
    """The featurizer of a policy method (see the table above); FM methods need ``model``."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method == "no_fm":
        return PixelFeaturizer()
    if model is None:
        raise ValueError(f"method {method!r} needs a vision-language model (model=...)")
    if method == "mf":
        return MFFeaturizer(model, **options)
    return FMFeaturizer(model, method="masked" if method == "ours" else "ivit", **options)


def featurizer_from_config(config: dict[str, Any], model: VisionLanguageModel | None = None) -> Featurizer:
    """Rebuild a featurizer from `to_config()`; loads the model by id unless an equal one is passed."""
    options = dict(config)
    kind = options.pop("kind", None)
    if kind == "pixels":
        return PixelFeaturizer()
    if kind not in ("fm", "mf"):
        raise ValueError(f"featurizer config kind must be 'pixels', 'fm' or 'mf', got {kind!r}")
    model_id = options.pop("model_id")
    if model is None:
        from da_engine.models import load_model

        model = load_model(model_id)
    elif model.model_id != model_id:
        raise ValueError(
            f"model must be {model_id!r} (the one this featurizer was built on), got {model.model_id!r}"
        )
    return FMFeaturizer(model, **options) if kind == "fm" else MFFeaturizer(model, **options)
