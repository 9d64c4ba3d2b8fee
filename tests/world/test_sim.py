from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from da_engine.world import PAPER_SCENARIOS, Scenario
from da_engine.world.dynamics import VehicleConfig, VehicleState, step_vehicle
from da_engine.world.expert import MANEUVERS, ExpertConfig
from da_engine.world.failures import FAILURES, boxes_overlap, soft_success
from da_engine.world.sim import DrivingSim, SimConfig


def _state(n: int, speed: float = 10.0) -> VehicleState:
    z = np.zeros(n)
    return VehicleState(z.copy(), z.copy(), z.copy(), np.full(n, speed), z.copy())


def test_bicycle_follows_arcs_exactly() -> None:
    cfg = VehicleConfig()
    state = _state(2)
    actions = np.asarray([[0.0, 10.0], [0.05, 10.0]])
    for _ in range(20):  # 2 s at 10 Hz
        step_vehicle(state, actions, 0.1, cfg, "curvature_speed", np.ones(2, bool))
    assert state.x[0] == pytest.approx(20.0) and state.y[0] == pytest.approx(0.0)
    # 20 m along a circle of radius 20 m: a 1 rad arc.
    assert state.heading[1] == pytest.approx(1.0)
    assert state.x[1] == pytest.approx(20 * np.sin(1.0)) and state.y[1] == pytest.approx(
        20 * (1 - np.cos(1.0))
    )
    # Speed tracks the target within the acceleration limit; inactive envs do not move.
    state = _state(2, speed=0.0)
    step_vehicle(
        state, np.asarray([[0.0, 20.0], [0.0, 20.0]]), 0.1, cfg, "curvature_speed", np.asarray([True, False])
    )
    assert (
        state.speed[0] == pytest.approx(cfg.max_accel * 0.1) and state.speed[1] == 0.0 and state.x[1] == 0.0
    )
    # Steering / acceleration actions: curvature = tan(steer) / wheelbase.
    state = _state(1)
    step_vehicle(state, np.asarray([[0.1, -2.0]]), 0.1, cfg, "steer_accel", np.ones(1, bool))
    assert state.curvature[0] == pytest.approx(np.tan(0.1) / cfg.wheelbase_m)
    assert state.speed[0] == pytest.approx(9.8)


def test_boxes_overlap() -> None:
    half = np.asarray([2.0, 1.0])
    a = np.zeros(2)
    assert boxes_overlap(a, np.asarray(0.0), half, np.asarray([3.9, 0.0]), np.asarray(0.0), half)
    assert not boxes_overlap(a, np.asarray(0.0), half, np.asarray([4.1, 0.0]), np.asarray(0.0), half)
    # Rotated by 90 degrees the second box is 1 m long along x: it reaches only to 3.0 - 1.0.
    assert not boxes_overlap(a, np.asarray(0.0), half, np.asarray([3.1, 0.0]), np.asarray(np.pi / 2), half)
    assert boxes_overlap(a, np.asarray(0.0), half, np.asarray([2.9, 0.0]), np.asarray(np.pi / 2), half)


def test_soft_success() -> None:
    assert soft_success(np.asarray([-1, 1, 101, 200, 201]), 200).tolist() == [1.0, 0.0, 0.5, 199 / 200, 1.0]
    with pytest.raises(ValueError, match="horizon_steps"):
        soft_success(np.asarray([1]), 0)


def _run(sim: DrivingSim, policy, steps: int | None = None) -> list[np.ndarray]:
    maneuvers = []
    for _ in range(steps or sim.config.horizon_steps):
        active = sim.failed_at < 0
        sim.step(policy(sim), active)
        maneuvers.append(sim.maneuver())
    return maneuvers


def test_expert_drives_every_paper_scenario() -> None:
    """The benchmark checks 100 trials per row; here 4 perturbed trials per row keep the suite fast."""
    scs = [sc for sc in PAPER_SCENARIOS.values() for _ in range(4)]
    sim = DrivingSim(SimConfig(start_lateral_m=1.0, start_heading_rad=0.04))
    sim.start(scs, list(range(len(scs))))
    _run(sim, DrivingSim.expert_action)
    assert sim.progress().min() == 1.0
    assert (sim.failure == 0).all()


def test_reactive_expert_swerves_late_and_hard_and_still_clears_every_paper_scenario() -> None:
    """The reactive variant (training labels): no planned ramp, the reference steps to the pass offset
    `reactive_range_m` before the hold; the catch-up gain must still clear every obstacle."""
    reactive = ExpertConfig(catch_up_freq=3.0, reactive_range_m=8.0)
    scs = [sc for sc in PAPER_SCENARIOS.values() for _ in range(2)]
    sims = {}
    for name, expert in (("planned", ExpertConfig()), ("reactive", reactive)):
        sim = DrivingSim(SimConfig(start_lateral_m=1.0, start_heading_rad=0.04, expert=expert))
        sim.start(scs, list(range(len(scs))))
        curvature = []
        for _ in range(sim.config.horizon_steps):
            action = sim.expert_action()
            curvature.append(action[:, 0])
            sim.step(action, sim.failed_at < 0)
        sims[name] = (sim, np.asarray(curvature))
    for sim, _ in sims.values():
        assert sim.progress().min() == 1.0 and (sim.failure == 0).all()
    (planned, planned_curvature), (late, late_curvature) = sims["planned"], sims["reactive"]
    swerves = planned.plan.amplitude > 0  # the planned ramp is at least ramp_min_m = 10 m long
    assert (late.plan.start - planned.plan.start)[swerves].min() >= 2.0 - 1e-9
    assert np.abs(late_curvature).max() > 1.5 * np.abs(planned_curvature).max()
    with pytest.raises(ValueError, match="reactive_range_m"):
        ExpertConfig(reactive_range_m=-1.0)


def _lane_keeper(sim: DrivingSim) -> np.ndarray:
    """The expert's controller with avoidance switched off: follows the lane centre into obstacles."""
    plan = sim.plan
    sim.plan = dataclasses.replace(plan, amplitude=np.zeros_like(plan.amplitude))
    action = sim.expert_action()
    sim.plan = plan
    return action


def test_each_failure_condition() -> None:
    sc = Scenario("rural", "summer")
    sim = DrivingSim(SimConfig(horizon_s=15.0))
    sim.start([sc] * 3, [1, 2, 3])
    steer = np.asarray([[0.0, 10.0], [-0.02, 10.0], [0.2, 10.0]])

    def policy(s: DrivingSim) -> np.ndarray:
        out = steer.copy()
        out[0] = _lane_keeper(s)[0]  # env 0: ignores obstacles -> collision
        return out

    _run(sim, policy)
    assert [FAILURES[c] for c in sim.failure] == ["collision", "off_lane", "heading"]
    assert (sim.failed_at > 0).all() and (sim.progress() < 1).all()
    # Progress counts the steps driven before the failing one.
    assert np.allclose(sim.progress(), (sim.failed_at - 1) / sim.config.horizon_steps)

    # No obstacles: the lane keeper drives the whole horizon.
    sim = DrivingSim(SimConfig(horizon_s=15.0, world=dataclasses.replace(SimConfig().world, obstacles=False)))
    sim.start([sc], [1])
    _run(sim, _lane_keeper)
    assert sim.progress()[0] == 1.0


def test_collision_margin() -> None:
    """Closer than the safety margin counts as a collision even without touching."""
    sc = Scenario("rural", "summer", actor="roadblock")
    margins = (0.0, 1.5)
    sims = []
    for margin in margins:
        cfg = SimConfig(
            failures=dataclasses.replace(SimConfig().failures, safety_margin_m=margin),
            expert=dataclasses.replace(SimConfig().expert, pass_margin_m=0.6),
        )
        sim = DrivingSim(cfg)
        sim.start([sc], [5])
        _run(sim, DrivingSim.expert_action)
        sims.append(sim)
    assert FAILURES[sims[0].failure[0]] == ""
    assert FAILURES[sims[1].failure[0]] == "collision"


def test_maneuver_labels_follow_the_avoidance() -> None:
    sim = DrivingSim(SimConfig(horizon_s=12.0))
    sim.start([Scenario("rural", "summer")], [3])
    names = [MANEUVERS[m[0]] for m in _run(sim, DrivingSim.expert_action)]
    # Collapse runs: lane keeping, swerve around the obstacle, return to the lane, lane keeping again.
    runs = [n for i, n in enumerate(names) if i == 0 or names[i - 1] != n]
    assert runs[:4] == ["lane_stable", "avoidance", "recovery", "lane_stable"]
    s_first = sim.world.obstacles.s[0, 0]
    # Avoidance starts before the ego reaches the obstacle and the ego is off to the left while passing.
    sim2 = DrivingSim(SimConfig(horizon_s=12.0))
    sim2.start([Scenario("rural", "summer")], [3])
    offsets, fronts = [], []
    for _ in range(sim2.config.horizon_steps):
        sim2.step(sim2.expert_action(), np.ones(1, bool))
        rear, centre = sim2.road_pose()
        if MANEUVERS[sim2.maneuver()[0]] == "avoidance":
            offsets.append(centre.d[0])
            fronts.append(centre.s[0] + sim2.config.vehicle.length_m / 2)
    assert min(fronts) < s_first - 15.0
    assert max(offsets) > sim2.plan.lane_centre[0] + 1.5
    # Perturbed starts without obstacles begin in recovery and settle into lane keeping.
    sim3 = DrivingSim(
        SimConfig(
            horizon_s=8.0, start_lateral_m=1.0, world=dataclasses.replace(SimConfig().world, obstacles=False)
        )
    )
    sim3.start([Scenario("urban", "summer")] * 6, list(range(6)))
    _, centre = sim3.road_pose()
    displaced = np.abs(centre.d - sim3.plan.lane_centre) > 0.4
    assert displaced.any()
    labels = np.asarray(_run(sim3, DrivingSim.expert_action))  # (steps, envs)
    assert np.all(MANEUVERS.index("recovery") == labels[0, displaced])
    assert np.all(labels[-1] == MANEUVERS.index("lane_stable"))
    assert not (labels == MANEUVERS.index("avoidance")).any()


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="horizon_s"):
        SimConfig(horizon_s=0.0)
    with pytest.raises(ValueError, match="action_type"):
        SimConfig(action_type="throttle")
    with pytest.raises(ValueError, match="VehicleConfig.width_m"):
        VehicleConfig(width_m=-1.0)
