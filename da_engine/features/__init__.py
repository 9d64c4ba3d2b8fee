"""Dense, patch- or region-aligned features: the paper's masked attention and one-pass baselines."""

from da_engine.features.dense import (
    DEFAULT_MASK,
    DEFAULT_NACLIP_SIGMA,
    DEFAULT_R,
    FACETS,
    METHODS,
    DenseFeatures,
    Method,
    dense,
)
from da_engine.features.masks import MASK_KINDS, MaskSpec, key_bias, patch_masks, region_masks
from da_engine.features.reference import dense_reference

__all__ = [
    "DEFAULT_MASK",
    "DEFAULT_NACLIP_SIGMA",
    "DEFAULT_R",
    "FACETS",
    "MASK_KINDS",
    "METHODS",
    "DenseFeatures",
    "MaskSpec",
    "Method",
    "dense",
    "dense_reference",
    "key_bias",
    "patch_masks",
    "region_masks",
]
