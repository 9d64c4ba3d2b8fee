"""The simulation core without pixels: worlds, ego dynamics, expert, failures and maneuvers.

`DrivingSim` holds a batch of episodes in lockstep. `DriveWorld` (env.py) adds the camera and the
gymnasium interface; the benchmark and tests drive `DrivingSim` directly when no frames are needed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from da_engine.world.dynamics import ACTION_TYPES, VehicleConfig, VehicleState, step_vehicle
from da_engine.world.expert import AvoidancePlan, ExpertConfig, expert_controls, maneuver_labels
from da_engine.world.failures import FAILURES, FailureConfig, boxes_overlap
from da_engine.world.layout import World, WorldConfig, build_world
from da_engine.world.road import wrap_angle
from da_engine.world.scenario import Scenario

_VIEW_MARGIN_M = 300.0  # road beyond the farthest reachable point, for the camera


@dataclass(frozen=True)
class SimConfig:
    """Episode settings. Start perturbations are uniform in +-start_lateral_m and +-start_heading_rad."""

    horizon_s: float = 20.0
    control_hz: float = 10.0
    action_type: str = "curvature_speed"
    start_lateral_m: float = 0.0
    start_heading_rad: float = 0.0
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    failures: FailureConfig = field(default_factory=FailureConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    def __post_init__(self) -> None:
        if not 0.5 <= self.horizon_s <= 600.0:
            raise ValueError(f"horizon_s must be in [0.5, 600] s, got {self.horizon_s}")
        if not 1.0 <= self.control_hz <= 100.0:
            raise ValueError(f"control_hz must be in [1, 100] Hz, got {self.control_hz}")
        if self.action_type not in ACTION_TYPES:
            raise ValueError(f"action_type must be one of {ACTION_TYPES}, got {self.action_type!r}")
        if not 0.0 <= self.start_lateral_m <= 2.0:
            raise ValueError(f"start_lateral_m must be in [0, 2] m, got {self.start_lateral_m}")
        if not 0.0 <= self.start_heading_rad <= 0.3:
            raise ValueError(f"start_heading_rad must be in [0, 0.3] rad, got {self.start_heading_rad}")
        if not self.expert.cruise_speed <= self.vehicle.max_speed:
            raise ValueError(
                f"expert cruise_speed {self.expert.cruise_speed} exceeds max_speed {self.vehicle.max_speed}"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def horizon_steps(self) -> int:
        return max(1, round(self.horizon_s * self.control_hz))

    def world_config(self) -> WorldConfig:
        """The world config with a road long enough for the horizon at top speed plus the view."""
        need = self.world.start_s + self.vehicle.max_speed * self.horizon_s + _VIEW_MARGIN_M
        return dataclasses.replace(self.world, road_length_m=max(self.world.road_length_m, need))


@dataclass
class RoadPose:
    """Road coordinates of a point per env: arc length, signed lateral offset, road heading there."""

    s: np.ndarray
    d: np.ndarray
    heading: np.ndarray


class DrivingSim:
    """Lockstep episodes of `num_envs` ego cars on their own worlds."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.world: World | None = None
        self.state: VehicleState | None = None

    # --- episodes ------------------------------------------------------------------------------------

    def start(self, scenarios: list[Scenario], seeds: list[int], env: np.ndarray | None = None) -> None:
        """Start new episodes: all envs (env=None; sets the batch size) or the envs `env`."""
        cfg = self.config
        world = build_world(scenarios, seeds, cfg.world_config())
        n_new = len(scenarios)
        rngs = [np.random.default_rng([int(seed), 0x5EED]) for seed in seeds]
        s0 = np.full(n_new, cfg.world.start_s)
        lateral = np.asarray([r.uniform(-1.0, 1.0) for r in rngs]) * cfg.start_lateral_m
        yaw = np.asarray([r.uniform(-1.0, 1.0) for r in rngs]) * cfg.start_heading_rad
        # The footprint centre starts on the lane centre (plus perturbation); the state is the rear axle.
        cx, cy, road_h = world.road.offset_point(s0, -world.road.half_width / 2 + lateral)
        heading = road_h + yaw
        back = cfg.vehicle.centre_offset_m
        state = VehicleState(
            cx - back * np.cos(heading),
            cy - back * np.sin(heading),
            heading,
            np.full(n_new, cfg.expert.cruise_speed),
            np.zeros(n_new),
        )
        plan = AvoidancePlan.from_world(world, cfg.vehicle, cfg.expert)
        if env is None or self.world is None:
            self.world, self.state, self.plan = world, state, plan
            self.t = np.zeros(n_new, dtype=np.int64)
            self.failure = np.zeros(n_new, dtype=np.int64)
            self.failed_at = np.full(n_new, -1, dtype=np.int64)
            self.distance = np.zeros(n_new)
            self.s_rear = s0 - back
            self.s_centre = s0.copy()
            return
        env = np.asarray(env)
        self.world.assign(env, world)
        for name in ("x", "y", "heading", "speed", "curvature"):
            getattr(self.state, name)[env] = getattr(state, name)
        self.plan = AvoidancePlan.from_world(self.world, cfg.vehicle, cfg.expert)
        self.t[env], self.failure[env], self.failed_at[env], self.distance[env] = 0, 0, -1, 0.0
        self.s_rear[env], self.s_centre[env] = s0 - back, s0

    @property
    def num_envs(self) -> int:
        return 0 if self.world is None else self.world.num_envs

    # --- geometry ------------------------------------------------------------------------------------

    def centre(self) -> tuple[np.ndarray, np.ndarray]:
        back = self.config.vehicle.centre_offset_m
        return (
            self.state.x + back * np.cos(self.state.heading),
            self.state.y + back * np.sin(self.state.heading),
        )

    def road_pose(self) -> tuple[RoadPose, RoadPose]:
        """Road coordinates of the rear axle and of the footprint centre (and remember them as guesses)."""
        road = self.world.road
        rear = RoadPose(*road.project(self.state.x, self.state.y, self.s_rear))
        centre = RoadPose(*road.project(*self.centre(), self.s_centre))
        self.s_rear, self.s_centre = rear.s, centre.s
        return rear, centre

    def heading_error(self, centre: RoadPose) -> np.ndarray:
        return wrap_angle(self.state.heading - centre.heading)

    # --- stepping ------------------------------------------------------------------------------------

    def expert_action(self, ignore_obstacles: np.ndarray | None = None) -> np.ndarray:
        """The expert's controls; envs where ``ignore_obstacles`` is True just follow their lane."""
        rear, _ = self.road_pose()
        plan = self.plan
        if ignore_obstacles is not None:
            plan = dataclasses.replace(
                plan, amplitude=np.where(np.asarray(ignore_obstacles)[:, None], 0.0, plan.amplitude)
            )
        return expert_controls(
            self.world,
            plan,
            rear.s,
            rear.d,
            rear.heading,
            self.state.heading,
            self.state.speed,
            self.config.vehicle,
            self.config.expert,
        )

    def step(self, actions: np.ndarray, active: np.ndarray) -> None:
        """Advance active envs by one control step and record their failures (actions already validated)."""
        cfg = self.config
        before = self.centre()
        step_vehicle(self.state, actions, cfg.dt, cfg.vehicle, cfg.action_type, active)
        after = self.centre()
        self.distance += np.hypot(after[0] - before[0], after[1] - before[1]) * active
        self.t += active
        code = np.where(active, self._failures(), 0)
        first = active & (code > 0) & (self.failed_at < 0)
        self.failed_at[first] = self.t[first]
        self.failure = np.where(active, code, self.failure)

    def _failures(self) -> np.ndarray:
        """Failure code (index into FAILURES) of each env's current state."""
        cfg, world = self.config, self.world
        _, centre = self.road_pose()
        obs = world.obstacles
        code = np.zeros(self.num_envs, dtype=np.int64)
        if obs.s.shape[1]:
            ox, oy, oh = world.road.offset_point(obs.s, obs.d)
            ego_xy = np.stack(self.centre(), axis=-1)[:, None, :]
            half_ego = (
                np.asarray([cfg.vehicle.length_m / 2, cfg.vehicle.width_m / 2]) + cfg.failures.safety_margin_m
            )
            hit = boxes_overlap(
                ego_xy,
                self.state.heading[:, None],
                half_ego,
                np.stack([ox, oy], axis=-1),
                oh,
                np.stack([obs.length / 2, obs.width / 2], -1),
            )
            code = np.where((hit & obs.valid).any(axis=1), FAILURES.index("collision"), code)
        off = np.abs(centre.d) > world.road.half_width
        code = np.where((code == 0) & off, FAILURES.index("off_lane"), code)
        turned = np.abs(self.heading_error(centre)) > np.radians(cfg.failures.max_heading_error_deg)
        return np.where((code == 0) & turned, FAILURES.index("heading"), code)

    def obstacle_ahead(self, centre: RoadPose) -> tuple[np.ndarray, np.ndarray]:
        """Distance along the road (m) and lateral gap (m) from the ego's footprint centre (``centre``, from
        `road_pose`) to the nearest obstacle it has not yet passed (footprints still overlapping along
        the road count); NaN if none.

        The gap is the obstacle's lateral offset minus the ego's (left positive), so a policy that
        steers towards the sign of the gap steers towards the obstacle.
        """
        obs = self.world.obstacles
        none = np.full(self.num_envs, np.nan)
        if not obs.s.shape[1]:
            return none, none.copy()
        ahead = obs.s - centre.s[:, None]
        not_passed = obs.valid & (ahead > -(obs.length + self.config.vehicle.length_m) / 2)
        nearest = np.where(not_passed, ahead, np.inf).argmin(axis=1)
        found = not_passed.any(axis=1)
        pick = (np.arange(self.num_envs), nearest)
        return np.where(found, ahead[pick], none), np.where(found, obs.d[pick] - centre.d, none)

    def maneuver(self) -> np.ndarray:
        rear, centre = self.road_pose()
        return maneuver_labels(self.plan, rear.s, centre.d, self.heading_error(centre), self.config.expert)

    def progress(self) -> np.ndarray:
        """Soft success so far: steps driven before the first failure over the horizon."""
        clean = np.where(self.failed_at > 0, self.failed_at - 1, self.t)
        return clean / self.config.horizon_steps
