"""Kinematic bicycle model of the ego car, integrated exactly along arcs.

The state point is the rear axle, where the kinematic bicycle has no side slip: heading rate is
speed x curvature and curvature = tan(steering) / wheelbase. Speed follows the commanded target with a
first-order response bounded by the acceleration limits (or takes a commanded acceleration directly).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACTION_TYPES: tuple[str, ...] = ("curvature_speed", "steer_accel")


@dataclass(frozen=True)
class VehicleConfig:
    """Ego car geometry and limits (metres, seconds, radians)."""

    wheelbase_m: float = 2.7
    length_m: float = 4.5
    width_m: float = 1.8
    rear_overhang_m: float = (
        0.9  # the footprint spans [-rear_overhang, length - rear_overhang] from the rear axle
    )
    max_curvature: float = 0.2  # 1/m (about 28 degrees of steering)
    max_speed: float = 20.0  # m/s
    max_accel: float = 3.0  # m/s^2
    max_decel: float = 6.0  # m/s^2
    speed_gain: float = 1.5  # 1/s, first-order tracking of the target speed
    substeps: int = 4  # integration steps per control step

    def __post_init__(self) -> None:
        positive = (
            "wheelbase_m",
            "length_m",
            "width_m",
            "max_curvature",
            "max_speed",
            "max_accel",
            "max_decel",
            "speed_gain",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"VehicleConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.rear_overhang_m < self.length_m:
            raise ValueError(
                f"VehicleConfig.rear_overhang_m must be in [0, length_m), got {self.rear_overhang_m}"
            )
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"VehicleConfig.substeps must be a positive int, got {self.substeps!r}")

    @property
    def max_steer_rad(self) -> float:
        return float(np.arctan(self.max_curvature * self.wheelbase_m))

    @property
    def centre_offset_m(self) -> float:
        """Distance from the rear axle forward to the centre of the footprint."""
        return self.length_m / 2 - self.rear_overhang_m

    def action_bounds(self, action_type: str) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of one env's action for `action_type`."""
        if action_type == "curvature_speed":
            return np.asarray([-self.max_curvature, 0.0]), np.asarray([self.max_curvature, self.max_speed])
        if action_type == "steer_accel":
            return (
                np.asarray([-self.max_steer_rad, -self.max_decel]),
                np.asarray([self.max_steer_rad, self.max_accel]),
            )
        raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {action_type!r}")


@dataclass
class VehicleState:
    """Batched ego state (arrays of shape (B,))."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    curvature: np.ndarray  # applied in the last step

    def copy(self) -> VehicleState:
        return VehicleState(*(a.copy() for a in (self.x, self.y, self.heading, self.speed, self.curvature)))


def step_vehicle(
    state: VehicleState,
    actions: np.ndarray,
    dt: float,
    cfg: VehicleConfig,
    action_type: str,
    active: np.ndarray,
) -> None:
    """Advance the envs where `active` by dt under `actions` (B, 2), in place. Actions must be validated."""
    if action_type == "curvature_speed":
        curvature, target = actions[:, 0], actions[:, 1]
        accel = None
    else:
        curvature, target = np.tan(actions[:, 0]) / cfg.wheelbase_m, None
        accel = actions[:, 1]
    h = dt / cfg.substeps
    x, y, heading, speed = state.x.copy(), state.y.copy(), state.heading.copy(), state.speed.copy()
    for _ in range(cfg.substeps):
        a = (
            np.clip(cfg.speed_gain * (target - speed), -cfg.max_decel, cfg.max_accel)
            if accel is None
            else accel
        )
        new_speed = np.clip(speed + a * h, 0.0, cfg.max_speed)
        ds = 0.5 * (speed + new_speed) * h
        turn = curvature * ds
        # Exact arc: chord length ds * sinc(turn / 2) along the mean heading.
        chord = ds * np.sinc(turn / (2 * np.pi))
        mid = heading + turn / 2
        x, y = x + chord * np.cos(mid), y + chord * np.sin(mid)
        heading, speed = heading + turn, new_speed
    for name, value in (("x", x), ("y", y), ("heading", heading), ("speed", speed), ("curvature", curvature)):
        getattr(state, name)[active] = value[active]
