"""Privileged expert: an avoidance planner (planned lateral offset) and a lane-following controller.

Planner. The reference path is the ego lane's centre, bent around every obstacle: the rear axle ramps
(quintic smoothstep) to a pass offset that clears the obstacle by `pass_margin_m` beside it, holds it
from before the ego's front reaches the obstacle until its rear has passed, then ramps back.
Reactive variant (`reactive_range_m` > 0, for training labels): the reference instead steps to the
pass offset once the ego is within that range of the hold, and back once it has passed, with no
feed-forward; the controller's catch-up gain then makes the swerve. Its labels depend only on what a
camera shows now (an obstacle in the lane within range, the current offset and heading), not on the
phase of a curve planned from the obstacle's distance to the metre.
Controller. Feed-forward curvature of the reference path plus PD feedback on lateral and heading
error, with gains scheduled on speed so the error dynamics keep natural frequency `natural_freq` and
damping `damping` at any speed, rising towards `catch_up_freq` far off the plan (no integral term is
needed: the feed-forward cancels the path's curvature, so there is no steady-state error to integrate).

Maneuver labels come from the same plan and the state, so they apply to any driver (expert or policy):
`avoidance` from the start of an obstacle's avoidance ramp until the ego has passed it; `recovery` while
returning to the lane after passing, or whenever off the lane centre or not aligned with the lane;
`lane_stable` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from da_engine.world.dynamics import VehicleConfig
from da_engine.world.layout import World
from da_engine.world.road import wrap_angle

MANEUVERS: tuple[str, ...] = ("lane_stable", "avoidance", "recovery")


@dataclass(frozen=True)
class ExpertConfig:
    """Expert planner and controller settings (metres, seconds, radians)."""

    cruise_speed: float = 10.0  # m/s
    natural_freq: float = 1.0  # rad/s of the lateral error dynamics on (or near) the plan
    # Far off the plan (an obstacle noticed late) a 1 rad/s tracker drives on into the obstacle. For
    # labels that teach the catch-up, the gain can rise with the lateral error, up to `catch_up_freq`
    # at `catch_up_error_m` (3 rad/s still swerves past an obstacle from 1 s behind the plan); near the
    # plan it stays soft, since a stiff tracker's actions hinge on heading errors of a hundredth of a
    # radian that no coarse feature grid resolves. Off (equal to natural_freq) by default.
    catch_up_freq: float = 1.0
    catch_up_error_m: float = 1.0
    reactive_range_m: float = 0.0  # > 0: the reactive variant (module docstring); 0: the planned S-curve
    damping: float = 0.9
    pass_margin_m: float = 0.9  # planned clearance beside an obstacle
    longitudinal_margin_m: float = 2.0  # pass offset held this far before and after an obstacle
    max_swerve_deg: float = 18.0  # lateral ramps are long enough to keep the planned heading below this
    ramp_min_m: float = 10.0  # ... and at least this long
    recovery_offset_m: float = 0.3  # |offset from lane centre| above this is recovery
    recovery_heading_rad: float = 0.05  # |heading error| above this is recovery

    def __post_init__(self) -> None:
        for name in (
            "cruise_speed",
            "natural_freq",
            "catch_up_freq",
            "catch_up_error_m",
            "damping",
            "ramp_min_m",
            "recovery_offset_m",
            "recovery_heading_rad",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExpertConfig.{name} must be > 0, got {getattr(self, name)}")
        if (
            not self.pass_margin_m >= 0
            or not self.longitudinal_margin_m >= 0
            or not self.reactive_range_m >= 0
        ):
            raise ValueError(
                "ExpertConfig.pass_margin_m, longitudinal_margin_m and reactive_range_m must be >= 0"
            )
        if not 5.0 <= self.max_swerve_deg <= 25.0:
            raise ValueError(f"ExpertConfig.max_swerve_deg must be in [5, 25], got {self.max_swerve_deg}")

    def ramp_m(self, amplitude: np.ndarray) -> np.ndarray:
        """Ramp length for lateral moves of `amplitude` metres (the quintic's steepest slope is 15/8)."""
        return np.maximum(self.ramp_min_m, 1.875 * amplitude / np.tan(np.radians(self.max_swerve_deg)))


def _smoothstep(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quintic smoothstep on [0, 1] and its first two derivatives (zero slope and curvature at both ends)."""
    t = np.clip(t, 0.0, 1.0)
    return t**3 * (10 - 15 * t + 6 * t**2), 30 * t**2 * (1 - t) ** 2, 60 * t * (1 - t) * (1 - 2 * t)


@dataclass
class AvoidancePlan:
    """Per env and obstacle (B, NO): where the avoidance starts/holds/ends (rear-axle arc length), and the
    lateral amplitude of the bump relative to the lane centre."""

    start: np.ndarray
    hold0: np.ndarray
    hold1: np.ndarray
    end: np.ndarray
    amplitude: np.ndarray
    lane_centre: np.ndarray  # (B,)
    reactive: bool = False  # step reference from start to hold1 (ExpertConfig.reactive_range_m)

    @classmethod
    def from_world(cls, world: World, vehicle: VehicleConfig, cfg: ExpertConfig) -> AvoidancePlan:
        obs = world.obstacles
        lane_centre = -world.road.half_width / 2
        pass_offset = obs.d + obs.width / 2 + vehicle.width_m / 2 + cfg.pass_margin_m
        amplitude = np.where(obs.valid, np.maximum(pass_offset - lane_centre[:, None], 0.0), 0.0)
        front = vehicle.length_m - vehicle.rear_overhang_m
        hold0 = obs.s - obs.length / 2 - cfg.longitudinal_margin_m - front
        hold1 = obs.s + obs.length / 2 + cfg.longitudinal_margin_m + vehicle.rear_overhang_m
        far = np.where(obs.valid, 0.0, 1e9)  # empty slots are pushed out of reach (finite: no NaN in ramps)
        if cfg.reactive_range_m > 0:
            start = hold0 - cfg.reactive_range_m
            return cls(start + far, hold0 + far, hold1 + far, hold1 + far, amplitude, lane_centre, True)
        ramp = cfg.ramp_m(amplitude)
        return cls(hold0 - ramp + far, hold0 + far, hold1 + far, hold1 + ramp + far, amplitude, lane_centre)

    def reference(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lateral reference d_ref(s) and its first two s-derivatives, for rear-axle arc lengths s (B,)."""
        if self.start.shape[1] == 0:
            return self.lane_centre.copy(), np.zeros_like(s), np.zeros_like(s)
        s = s[:, None]
        if self.reactive:
            inside = (s >= self.start) & (s <= self.hold1)
            offset = np.where(inside, self.amplitude, 0.0).max(axis=1)
            return self.lane_centre + offset, np.zeros(len(s)), np.zeros(len(s))
        up, up1, up2 = _smoothstep((s - self.start) / (self.hold0 - self.start))
        down, down1, down2 = _smoothstep((s - self.hold1) / (self.end - self.hold1))
        ramp = self.hold0 - self.start
        rising = s < self.hold0
        value = np.where(rising, up, 1.0 - down)
        slope = np.where(rising, up1 / ramp, -down1 / ramp)
        bend = np.where(rising, up2 / ramp**2, -down2 / ramp**2)
        j = np.argmax(value * self.amplitude, axis=1)[:, None]  # overlapping bumps: follow the larger offset

        def pick(a: np.ndarray) -> np.ndarray:
            return np.take_along_axis(a * self.amplitude, j, axis=1)[:, 0]

        return self.lane_centre + pick(value), pick(slope), pick(bend)

    def phase(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per env: moving out to / passing an obstacle (start..hold1), or returning after it (hold1..end)."""
        s = s[:, None]
        relevant = self.amplitude > 0
        passing = ((s >= self.start) & (s <= self.hold1) & relevant).any(axis=1)
        returning = ((s > self.hold1) & (s <= self.end) & relevant).any(axis=1)
        return passing, returning & ~passing


def expert_controls(
    world: World,
    plan: AvoidancePlan,
    s: np.ndarray,
    d: np.ndarray,
    road_heading: np.ndarray,
    heading: np.ndarray,
    speed: np.ndarray,
    vehicle: VehicleConfig,
    cfg: ExpertConfig,
) -> np.ndarray:
    """(curvature, target speed) (B, 2) from the rear axle's road coordinates (s, d, road heading)."""
    _, _, _, kappa_road = world.road.at(s)
    d_ref, d1, d2 = plan.reference(s)
    # Tangent direction and curvature of the offset path d_ref(s) beside a centreline of curvature kappa.
    path_heading = road_heading + np.arctan(d1 / np.maximum(1.0 - kappa_road * d_ref, 0.2))
    kappa_ref = kappa_road / np.maximum(1.0 - kappa_road * d_ref, 0.2) + d2 / (1.0 + d1**2) ** 1.5
    v = np.maximum(speed, 2.0)
    off_plan = np.clip(np.abs(d - d_ref) / cfg.catch_up_error_m, 0.0, 1.0)
    freq = cfg.natural_freq + (cfg.catch_up_freq - cfg.natural_freq) * off_plan
    k_lat = (freq / v) ** 2
    k_head = 2 * cfg.damping * freq / v
    curvature = kappa_ref - k_head * wrap_angle(heading - path_heading) - k_lat * (d - d_ref)
    curvature = np.clip(curvature, -vehicle.max_curvature, vehicle.max_curvature)
    return np.stack([curvature, np.full_like(curvature, cfg.cruise_speed)], axis=1)


def maneuver_labels(
    plan: AvoidancePlan, s: np.ndarray, d: np.ndarray, heading_error: np.ndarray, cfg: ExpertConfig
) -> np.ndarray:
    """Index into MANEUVERS per env (`s`: rear axle; `d`, `heading_error`: footprint centre)."""
    passing, returning = plan.phase(s)
    off = (np.abs(d - plan.lane_centre) > cfg.recovery_offset_m) | (
        np.abs(heading_error) > cfg.recovery_heading_rad
    )
    return np.where(passing, 1, np.where(returning | off, 2, 0))
