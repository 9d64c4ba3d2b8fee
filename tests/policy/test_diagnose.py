"""`da_engine.policy.diagnose` on scripted rollouts: closed-loop error and how a collision came about."""

from __future__ import annotations

import json

import numpy as np
import pytest

from da_engine.evaluate import Rollout, ScenarioResult
from da_engine.policy.diagnose import curvature_error_by_maneuver, failure_lead_up

STEPS = 6


def _run() -> ScenarioResult:
    """Two trials that both hit their obstacle on the last step, and one that drives clean."""
    ahead = np.array([[12.0, 10.0, 8.0, 6.0, 4.0, 2.0]] * 3).T
    gap = np.stack(
        [
            [-0.5, -1.5, -2.6, -2.5, -2.1, -1.8],  # swerved to 2.6 m, then steered back into it
            [0.1, 0.2, 0.4, 0.6, 0.8, 1.0],  # swerved, too little and too late
            [-0.5, -1.5, -2.6, -2.6, -2.6, -2.6],
        ],
        axis=1,
    )
    ahead[:2, 1] = [1.0, 0.5]  # trial 1: the previous obstacle was still the nearest one
    policy = np.zeros((STEPS, 3, 2))
    expert = np.zeros((STEPS, 3, 2))
    policy[..., 0] = 0.01
    expert[:3, :, 0] = 0.05  # the first three steps are labelled avoidance
    maneuvers = np.array([["avoidance"] * 3] * 3 + [["lane_stable"] * 3] * 3)
    rollout = Rollout(
        actions=policy,
        ego={"obstacle_ahead_m": ahead, "obstacle_gap_m": gap, "lateral_offset": np.zeros((STEPS, 3))},
        maneuvers=maneuvers,
        alive=np.ones((STEPS, 3), dtype=bool),
        frames=None,
        expert_actions=expert,
    )
    return ScenarioResult(
        "ID",
        seeds=np.arange(3),
        soft_success=np.array([5 / STEPS, 5 / STEPS, 1.0]),
        failure_step=np.array([STEPS, STEPS, 0]),
        failure_reason=np.array(["collision", "collision", ""]),
        failure_maneuver=np.array(["avoidance", "avoidance", ""]),
        horizon_steps=STEPS,
        rollout=rollout,
    )


def test_curvature_error_is_averaged_per_maneuver_over_driven_steps() -> None:
    errors = curvature_error_by_maneuver(_run())
    assert errors["avoidance"] == pytest.approx(0.04)
    assert errors["lane_stable"] == pytest.approx(0.01)
    assert errors["recovery"] is None


def test_collisions_are_told_apart_by_the_clearance_given_back() -> None:
    steered_back = failure_lead_up(
        _run(), trial=np.int64(0), lead_steps=10, margin_m=0.2
    )  # as flatnonzero gives
    assert json.loads(json.dumps(steered_back)) == steered_back  # the CLI prints it as JSON
    assert steered_back["collision"] == {
        "ahead_m": 2.0,
        "gap_m": -1.8,
        "peak_gap_m": -2.6,
        "peak_ahead_m": 8.0,
        "kind": "gave clearance back",
    }
    assert [s["step"] for s in steered_back["steps"]] == list(range(1, STEPS + 1))
    too_little = failure_lead_up(_run(), trial=1, lead_steps=10, margin_m=0.2)
    assert too_little["collision"]["kind"] == "never swerved enough"
    # Only the approach to the obstacle that was hit counts: the earlier rows named another one.
    assert too_little["collision"]["peak_ahead_m"] == 2.0
    short = failure_lead_up(_run(), trial=0, lead_steps=2, margin_m=0.2)
    assert [s["step"] for s in short["steps"]] == [5, 6] and short["collision"][
        "kind"
    ] == "gave clearance back"


def test_rollouts_without_expert_actions_are_refused() -> None:
    run = _run()
    run.rollout.expert_actions = None
    with pytest.raises(ValueError, match="expert actions"):
        curvature_error_by_maneuver(run)
