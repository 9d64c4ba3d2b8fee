"""DriveWorld: a gymnasium vector env over `DrivingSim` with a batched first-person camera.

Semantics (gymnasium >= 1.0 vector API):
- `reset(seed, options)` -> (obs, info); `step(actions)` -> (obs, reward, terminated, truncated, info).
- obs: uint8 RGB frames (num_envs, H, W, 3), rendered for all envs in one batched call per step.
- actions: float (num_envs, 2): (curvature [1/m], target speed [m/s]) by default, or
  (steering [rad], acceleration [m/s^2]) with action_type="steer_accel". Values outside the action
  space, NaN or inf raise ValueError naming the field and the envs, before any env changes; with
  invalid_action="fail" those envs instead end with failure "invalid_action" and the rest step normally.
- reward: 1 / horizon_steps per step driven without failure, so an episode's return is its soft success.
- terminated: the step failed (info["failure"] says why); truncated: the horizon was reached.
- autoreset="next_step" (gymnasium's default): the step after an env's episode ended resets it, ignores
  its action and returns its first observation with reward 0 and both flags False.
  autoreset="disabled": ended envs stay frozen (same observation, reward 0, flags stay as they ended)
  until `reset(options={"reset_mask": mask})`; this is what lockstep evaluation wants.
- Determinism: `reset(seed=s)` fixes every env's sequence of episodes (env i draws episode seeds from
  its own generator seeded by (s, i), or (s[i], i) for a list of seeds), independent of when other envs
  reset. `reset(seed=[...], options={"env_index": [...]})` seeds env i's generator with
  (s[i], env_index[i]) instead: a block of envs then runs the episodes a larger batch's envs at those
  positions would (sharded evaluation).

info (arrays over envs): "ego" {x, y, heading, speed, lateral_offset, heading_error, obstacle_ahead_m,
obstacle_gap_m} (footprint centre, lateral offset from the road centreline, left positive; distance
along the road to the nearest obstacle not yet passed and its lateral offset minus the ego's, NaN when
none is left), "maneuver", "failure" ("" or the reason),
"scenario" (code), "progress" (soft success so far), "t" (step in episode), "distance_m",
"episode_seed", and "labels" (num_envs, H, W) uint8 when render_labels=True.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from da_engine.world.dynamics import VehicleConfig
from da_engine.world.expert import MANEUVERS, ExpertConfig
from da_engine.world.failures import FAILURES, FailureConfig
from da_engine.world.layout import World, WorldConfig
from da_engine.world.render import Camera, Renderer
from da_engine.world.scenario import Scenario, as_scenario
from da_engine.world.sim import DrivingSim, SimConfig

AUTORESET_MODES = {"next_step": AutoresetMode.NEXT_STEP, "disabled": AutoresetMode.DISABLED}
INVALID_ACTION_MODES: tuple[str, ...] = ("raise", "fail")
INVALID_ACTION = "invalid_action"  # failure reason of envs given a bad action under invalid_action="fail"
EGO_FIELDS: tuple[str, ...] = (
    "x",
    "y",
    "heading",
    "speed",
    "lateral_offset",
    "heading_error",
    "obstacle_ahead_m",
    "obstacle_gap_m",
)


class DriveWorld(VectorEnv):
    """`num_envs` closed-loop driving episodes stepped in lockstep; env i runs scenarios[i % len]."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"]}

    def __init__(
        self,
        scenarios: Sequence[Scenario | str] | Scenario | str,
        num_envs: int,
        height: int = 96,
        width: int = 160,
        horizon_s: float = 20.0,
        control_hz: float = 10.0,
        obstacles: bool = True,
        render_labels: bool = False,
        cruise_speed: float = 10.0,
        start_lateral_m: float = 0.0,
        start_heading_rad: float = 0.0,
        action_type: str = "curvature_speed",
        autoreset: str = "next_step",
        invalid_action: str = "raise",
        vehicle: VehicleConfig | None = None,
        failures: FailureConfig | None = None,
        world: WorldConfig | None = None,
        camera: Camera | None = None,
        expert: ExpertConfig | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if autoreset not in AUTORESET_MODES:
            raise ValueError(f"autoreset must be one of {tuple(AUTORESET_MODES)}, got {autoreset!r}")
        if invalid_action not in INVALID_ACTION_MODES:
            raise ValueError(f"invalid_action must be one of {INVALID_ACTION_MODES}, got {invalid_action!r}")
        self.scenarios = self._scenario_list(scenarios)
        self.num_envs = int(num_envs)
        world_cfg = dataclasses.replace(world or WorldConfig(), obstacles=bool(obstacles))
        self.sim = DrivingSim(
            SimConfig(
                horizon_s=horizon_s,
                control_hz=control_hz,
                action_type=action_type,
                start_lateral_m=start_lateral_m,
                start_heading_rad=start_heading_rad,
                vehicle=vehicle or VehicleConfig(),
                expert=dataclasses.replace(expert or ExpertConfig(), cruise_speed=cruise_speed),
                failures=failures or FailureConfig(),
                world=world_cfg,
            )
        )
        cam = camera or Camera(height=height, width=width)
        if (cam.height, cam.width) != (height, width) and camera is not None:
            raise ValueError(
                f"camera size {(cam.height, cam.width)} differs from height, width {(height, width)}"
            )
        self.renderer = Renderer(cam)
        self.render_labels = bool(render_labels)
        self.autoreset = autoreset
        self.invalid_action = invalid_action
        self.metadata = {**self.metadata, "autoreset_mode": AUTORESET_MODES[autoreset]}
        self.render_mode = "rgb_array"

        low, high = self.sim.config.vehicle.action_bounds(action_type)
        self.single_action_space = gym.spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = gym.spaces.Box(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._env_rngs: list[np.random.Generator] = []
        self._episode_seed = np.zeros(self.num_envs, dtype=np.int64)
        self._env_scenarios: list[Scenario] = []
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._done = np.zeros(self.num_envs, dtype=bool)
        self._terminated = np.zeros(self.num_envs, dtype=bool)
        self._truncated = np.zeros(self.num_envs, dtype=bool)
        self._invalid = np.zeros(self.num_envs, dtype=bool)
        self._obs: np.ndarray | None = None
        self._labels: np.ndarray | None = None

    # --- configuration ---------------------------------------------------------------------------------

    @staticmethod
    def _scenario_list(scenarios: Sequence[Scenario | str] | Scenario | str) -> list[Scenario]:
        if isinstance(scenarios, Scenario | str):
            scenarios = [scenarios]
        if not len(scenarios):
            raise ValueError("scenarios must name at least one Scenario or scenario code")
        return [as_scenario(sc) for sc in scenarios]

    @property
    def horizon_steps(self) -> int:
        return self.sim.config.horizon_steps

    @property
    def world(self) -> World | None:
        """The batched worlds of the current episodes (None before the first reset)."""
        return self.sim.world

    # --- gymnasium API --------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start episodes. options: "reset_mask" (bool per env: reset only those), "scenarios" (new list),
        "env_index" (with a seed: the index each env's generator is seeded with, see the module doc)."""
        options = dict(options or {})
        unknown = set(options) - {"reset_mask", "scenarios", "env_index"}
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}; accepted: reset_mask, scenarios, env_index"
            )
        if "scenarios" in options:
            self.scenarios = self._scenario_list(options["scenarios"])
        env_index = options.get("env_index")
        if env_index is not None and seed is None:
            raise ValueError("env_index: needs a seed (it says how the given seeds seed each env)")
        if seed is not None or not self._env_rngs:
            self._seed_envs(seed, env_index)
        mask = np.ones(self.num_envs, dtype=bool)
        if options.get("reset_mask") is not None:
            mask = np.asarray(options["reset_mask"], dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
            if self.sim.world is None and not mask.all():
                raise ValueError("the first reset must reset every env (reset_mask all True)")
        self._start(np.nonzero(mask)[0])
        self._render()
        return self._obs, self._info(failure=np.where(mask, 0, self.sim.failure))

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self.sim.world is None:
            raise RuntimeError("call reset() before step()")
        actions, invalid = self._validate(actions)
        resetting = self._needs_reset.copy()
        if resetting.any():
            self._start(np.nonzero(resetting)[0])
        active = ~resetting & ~self._done & ~invalid
        self.sim.step(actions, active)
        failure = np.where(active, self.sim.failure, 0)
        terminated = active & (failure > 0)
        truncated = active & ~terminated & (self.sim.t >= self.horizon_steps)
        reward = np.where(active & (failure == 0), 1.0 / self.horizon_steps, 0.0)
        # Envs failed by an invalid action end here, their state untouched.
        new_invalid = invalid & ~resetting & ~self._done
        terminated |= new_invalid
        self._invalid |= new_invalid
        first = new_invalid & (self.sim.failed_at < 0)
        self.sim.failed_at[first] = self.sim.t[first] + 1  # as if this step failed
        ended = terminated | truncated
        if self.autoreset == "next_step":
            self._needs_reset = ended
        else:
            self._done |= ended
            self._terminated |= terminated
            self._truncated |= truncated
            terminated, truncated = self._terminated.copy(), self._truncated.copy()
        self._render()
        codes = (
            np.where(active | new_invalid, failure, 0) if self.autoreset == "next_step" else self.sim.failure
        )
        return self._obs, reward.astype(np.float64), terminated, truncated, self._info(failure=codes)

    def expert_action(self, ignore_obstacles: np.ndarray | None = None) -> np.ndarray:
        """The privileged expert's (curvature, target speed) per env for the current states, (num_envs, 2).

        ``ignore_obstacles`` (bool per env): those envs get the plain lane-following action, as if their
        obstacles were not there (data collection uses it to simulate a late reaction).
        """
        if self.sim.world is None:
            raise RuntimeError("call reset() before expert_action()")
        if self.sim.config.action_type != "curvature_speed":
            raise ValueError(
                "expert_action() gives (curvature, target speed); the env uses action_type "
                f"{self.sim.config.action_type!r}"
            )
        if ignore_obstacles is not None and np.shape(ignore_obstacles) != (self.num_envs,):
            raise ValueError(
                f"ignore_obstacles must have shape ({self.num_envs},), got {np.shape(ignore_obstacles)}"
            )
        return self.sim.expert_action(ignore_obstacles).astype(np.float32)

    def render(self) -> np.ndarray | None:
        return self._obs

    def close(self, **kwargs: Any) -> None:
        self.closed = True

    # --- internals ------------------------------------------------------------------------------------

    def _seed_envs(self, seed: int | Sequence[int] | None, env_index: Sequence[int] | None = None) -> None:
        if env_index is None:
            index = list(range(self.num_envs))
        else:
            index = [int(i) for i in env_index]
            if len(index) != self.num_envs or min(index) < 0 or len(set(index)) != len(index):
                raise ValueError(
                    f"env_index must be {self.num_envs} distinct ints >= 0 (one per env), "
                    f"got {list(env_index)}"
                )
        if seed is None:
            seeds = [int(np.random.SeedSequence().entropy % (2**63))] * self.num_envs
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed)] * self.num_envs
        else:
            seeds = [int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or a list of {self.num_envs} ints, got {len(seeds)}")
        self._env_rngs = [np.random.default_rng([s, i]) for i, s in zip(index, seeds, strict=True)]

    def _start(self, env: np.ndarray) -> None:
        seeds = [int(self._env_rngs[i].integers(2**62)) for i in env.tolist()]
        scenarios = [self.scenarios[i % len(self.scenarios)] for i in env.tolist()]
        if self.sim.world is None or env.size == self.num_envs:
            self.sim.start(scenarios, seeds)
            self._env_scenarios = list(scenarios)
        else:
            self.sim.start(scenarios, seeds, env)
            for i, sc in zip(env.tolist(), scenarios, strict=True):
                self._env_scenarios[i] = sc
        self._episode_seed[env] = seeds
        for flags in (self._needs_reset, self._done, self._terminated, self._truncated, self._invalid):
            flags[env] = False

    def _validate(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {actions.shape}")
        low, high = self.single_action_space.low, self.single_action_space.high
        names = (
            ("curvature", "target speed")
            if self.sim.config.action_type == "curvature_speed"
            else ("steering", "acceleration")
        )
        bad = np.zeros(self.num_envs, dtype=bool)
        problems = []
        for k, name in enumerate(names):
            col = actions[:, k]
            nonfinite = ~np.isfinite(col)
            outside = np.isfinite(col) & ((col < low[k] - 1e-6) | (col > high[k] + 1e-6))
            if nonfinite.any():
                problems.append(
                    f"actions[:, {k}] ({name}) is NaN/inf in envs {np.nonzero(nonfinite)[0].tolist()}"
                )
            if outside.any():
                problems.append(
                    f"actions[:, {k}] ({name}) must be in [{low[k]:g}, {high[k]:g}], got "
                    f"{col[outside].tolist()[:4]} in envs {np.nonzero(outside)[0].tolist()}"
                )
            bad |= nonfinite | outside
        if problems and self.invalid_action == "raise":
            raise ValueError("; ".join(problems))
        # Bad rows never reach the dynamics: replace them by a harmless action before integrating.
        safe = np.where(bad[:, None], np.clip(0.0, low, high)[None, :], np.clip(actions, low, high))
        return safe, bad

    def _render(self) -> None:
        sim = self.sim
        out = self.renderer.render(
            sim.world,
            sim.state.x,
            sim.state.y,
            sim.state.heading,
            sim.s_rear,
            frame_seed=self._episode_seed * 1009 + sim.t,
            labels=self.render_labels,
        )
        self._obs, self._labels = out.rgb, out.labels

    def _info(self, failure: np.ndarray) -> dict[str, Any]:
        sim = self.sim
        rear, centre = sim.road_pose()
        cx, cy = sim.centre()
        obstacle_ahead, obstacle_gap = sim.obstacle_ahead(centre)
        ego = {
            "x": cx,
            "y": cy,
            "heading": sim.state.heading.copy(),
            "speed": sim.state.speed.copy(),
            "lateral_offset": centre.d,
            "heading_error": sim.heading_error(centre),
            "obstacle_ahead_m": obstacle_ahead,
            "obstacle_gap_m": obstacle_gap,
        }
        reasons = np.asarray(FAILURES, dtype=object)[failure]
        reasons[self._invalid] = INVALID_ACTION
        info: dict[str, Any] = {
            "ego": ego,
            "maneuver": np.asarray(MANEUVERS, dtype=object)[sim.maneuver()],
            "failure": reasons,
            "scenario": np.asarray([sc.code for sc in self._env_scenarios], dtype=object),
            "progress": sim.progress(),
            "t": sim.t.copy(),
            "distance_m": sim.distance.copy(),
            "episode_seed": self._episode_seed.copy(),
        }
        if self.render_labels:
            info["labels"] = self._labels
        return info
