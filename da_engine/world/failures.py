"""Failure conditions of the paper and the soft success metric.

A step fails when, after it, the ego car
- `collision`: its footprint, grown by `safety_margin_m`, overlaps an obstacle's footprint
  (separating-axis test on oriented rectangles) - this also covers "closer than a safety margin";
- `off_lane`: the centre of its footprint is off the paved road (|d| > half the road width);
- `heading`: its heading differs from the lane direction by more than `max_heading_error_deg`.
When several hold, the first in that order is reported. Soft success is the fraction of the horizon
driven before the first failure: (steps that did not fail) / (horizon steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAILURES: tuple[str, ...] = ("", "collision", "off_lane", "heading")


@dataclass(frozen=True)
class FailureConfig:
    safety_margin_m: float = 0.3
    max_heading_error_deg: float = 30.0

    def __post_init__(self) -> None:
        if not self.safety_margin_m >= 0:
            raise ValueError(f"FailureConfig.safety_margin_m must be >= 0, got {self.safety_margin_m}")
        if not 0 < self.max_heading_error_deg < 90:
            raise ValueError(
                f"FailureConfig.max_heading_error_deg must be in (0, 90), got {self.max_heading_error_deg}"
            )


def _normal(axis: np.ndarray) -> np.ndarray:
    return np.stack([-axis[..., 1], axis[..., 0]], axis=-1)


def boxes_overlap(
    centre_a: np.ndarray,
    heading_a: np.ndarray,
    half_a: np.ndarray,
    centre_b: np.ndarray,
    heading_b: np.ndarray,
    half_b: np.ndarray,
) -> np.ndarray:
    """Separating-axis test for oriented rectangles, broadcasting over leading axes.

    centre (..., 2), heading (...), half extents (..., 2) as (half length, half width).
    """
    delta = centre_b - centre_a
    axes_a = np.stack([np.cos(heading_a), np.sin(heading_a)], axis=-1)
    axes_b = np.stack([np.cos(heading_b), np.sin(heading_b)], axis=-1)
    separated = np.zeros(np.broadcast_shapes(delta.shape[:-1], heading_a.shape, heading_b.shape), dtype=bool)
    normals_a, normals_b = _normal(axes_a), _normal(axes_b)
    for axis in (axes_a, normals_a, axes_b, normals_b):
        dist = np.abs((delta * axis).sum(-1))
        reach_a = half_a[..., 0] * np.abs((axes_a * axis).sum(-1)) + half_a[..., 1] * np.abs(
            (normals_a * axis).sum(-1)
        )
        reach_b = half_b[..., 0] * np.abs((axes_b * axis).sum(-1)) + half_b[..., 1] * np.abs(
            (normals_b * axis).sum(-1)
        )
        separated |= dist > reach_a + reach_b
    return ~separated


def soft_success(failure_step: np.ndarray, horizon_steps: int) -> np.ndarray:
    """Fraction of the horizon driven before the first failure.

    `failure_step` (N,) is the 1-based step at which each episode failed, or -1 / >= horizon for none.
    """
    failure_step = np.asarray(failure_step)
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    clean = np.where((failure_step >= 1) & (failure_step <= horizon_steps), failure_step - 1, horizon_steps)
    return clean / horizon_steps
