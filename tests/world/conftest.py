"""Shared fixtures for DriveWorld tests: tiny batches, one thread (the machine is shared)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from da_engine.world import PAPER_SCENARIOS, Renderer, World, WorldConfig, build_world

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def renderer() -> Renderer:
    return Renderer()


@pytest.fixture(scope="session")
def paper_world() -> World:
    """One environment per paper scenario, an obstacle centred 75 m along the road."""
    scenarios = list(PAPER_SCENARIOS.values())
    return build_world(
        scenarios,
        list(range(len(scenarios))),
        WorldConfig(road_length_m=400.0),
        obstacle_s=[np.asarray([60.0 + 15.0])] * len(scenarios),
    )


def _pose_in_lane(world: World, s: float) -> tuple[np.ndarray, ...]:
    s_arr = np.full(world.num_envs, s)
    x, y, h = world.road.offset_point(s_arr, -world.road.half_width / 2)
    return x, y, h, s_arr


@pytest.fixture(scope="session")
def lane_pose():
    """f(world, s) -> ego poses (x, y, heading, s) at the centre of the right lane at arc length s."""
    return _pose_in_lane
