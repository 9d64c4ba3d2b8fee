from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from da_engine.world import CLASSES, PAPER_SCENARIOS
from da_engine.world.env import EGO_FIELDS, DriveWorld

SMALL = {"height": 32, "width": 48, "horizon_s": 3.0}
ROWS = [PAPER_SCENARIOS[k] for k in ("ID", "USRDA", "RSDNC")]


def _env(**kw) -> DriveWorld:
    return DriveWorld(ROWS, num_envs=kw.pop("num_envs", 3), **{**SMALL, **kw})


def test_spaces_and_info() -> None:
    env = _env(render_labels=True)
    assert isinstance(env, gym.vector.VectorEnv)
    assert env.observation_space.shape == (3, 32, 48, 3) and env.single_action_space.shape == (2,)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.uint8 and obs.shape == (3, 32, 48, 3) and env.observation_space.contains(obs)
    assert set(info["ego"]) == set(EGO_FIELDS)
    assert list(info["scenario"]) == [sc.code for sc in ROWS]
    assert set(info["maneuver"]) <= {"lane_stable", "avoidance", "recovery"}
    assert list(info["failure"]) == ["", "", ""]
    assert info["labels"].shape == (3, 32, 48) and info["labels"].max() < len(CLASSES)
    obs, reward, terminated, truncated, info = env.step(env.expert_action())
    assert reward.shape == terminated.shape == truncated.shape == (3,)
    assert np.allclose(reward, 1.0 / env.horizon_steps) and info["t"].tolist() == [1, 1, 1]


def _rollout(env: DriveWorld, seed: int, steps: int) -> tuple[list[np.ndarray], list[dict]]:
    obs, info = env.reset(seed=seed)
    frames, infos = [obs], [info]
    for _ in range(steps):
        obs, _, _, _, info = env.step(env.expert_action())
        frames.append(obs)
        infos.append(info)
    return frames, infos


def test_deterministic_under_seed() -> None:
    a, ia = _rollout(_env(), 5, 8)
    b, ib = _rollout(_env(), 5, 8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert all(np.array_equal(x["ego"]["x"], y["ego"]["x"]) for x, y in zip(ia, ib, strict=True))
    c, _ = _rollout(_env(), 6, 1)
    assert not np.array_equal(a[0], c[0])


def test_a_block_of_envs_reruns_a_larger_batchs_episodes_with_env_index() -> None:
    """What sharded evaluation relies on: envs 3 and 4 of a batch of 5, run as a batch of 2."""
    whole = DriveWorld([PAPER_SCENARIOS["ID"]], num_envs=5, **SMALL)
    block = DriveWorld([PAPER_SCENARIOS["ID"]], num_envs=2, **SMALL)
    frames, _ = whole.reset(seed=[10, 11, 12, 13, 14])
    shard, _ = block.reset(seed=[13, 14], options={"env_index": [3, 4]})
    plain, _ = DriveWorld([PAPER_SCENARIOS["ID"]], num_envs=2, **SMALL).reset(seed=[13, 14])
    assert np.array_equal(shard, frames[3:]) and not np.array_equal(plain, frames[3:])
    for _ in range(6):
        frames, _, _, _, info = whole.step(whole.expert_action())
        shard, _, _, _, shard_info = block.step(block.expert_action())
        assert np.array_equal(shard, frames[3:])
    np.testing.assert_array_equal(shard_info["ego"]["x"], info["ego"]["x"][3:])


@pytest.mark.parametrize(
    ("seed", "env_index", "match"),
    [
        (None, [0, 1, 2], "env_index: needs a seed"),
        ([1, 2, 3], [0, 1], "env_index must be 3 distinct ints >= 0"),
        ([1, 2, 3], [0, 0, 1], "env_index must be 3 distinct ints >= 0"),
        ([1, 2, 3], [-1, 0, 1], "env_index must be 3 distinct ints >= 0"),
    ],
)
def test_bad_env_index_raises(seed, env_index, match) -> None:
    with pytest.raises(ValueError, match=match):
        _env().reset(seed=seed, options={"env_index": env_index})


def test_return_is_soft_success_and_next_step_autoreset() -> None:
    env = _env(num_envs=2)
    env.reset(seed=1)
    total = np.zeros(2)
    for _ in range(env.horizon_steps):
        _, reward, terminated, truncated, info = env.step(env.expert_action())
        total += reward
    assert truncated.all() and not terminated.any()
    assert np.allclose(total, 1.0) and np.allclose(info["progress"], 1.0)
    seeds = info["episode_seed"].copy()
    # Next step: both envs start new episodes; the action is ignored, reward 0, flags False.
    _, reward, terminated, truncated, info = env.step(np.full((2, 2), [0.2, 20.0]))
    assert (reward == 0).all() and not (terminated | truncated).any()
    assert info["t"].tolist() == [0, 0] and (info["episode_seed"] != seeds).all()


def test_disabled_autoreset_freezes_finished_envs() -> None:
    env = _env(num_envs=2, autoreset="disabled")
    env.reset(seed=2)
    action = env.expert_action()
    action[1] = [0.2, 10.0]  # env 1 turns hard -> heading failure within a second
    for _ in range(15):
        obs, reward, terminated, truncated, info = env.step(action)
        action = env.expert_action()
        action[1] = [0.2, 10.0]
    assert terminated[1] and info["failure"][1] == "heading" and reward[1] == 0.0
    frozen_t = info["t"][1]
    obs2, _, terminated2, _, info2 = env.step(action)
    assert terminated2[1] and info2["t"][1] == frozen_t and np.array_equal(obs2[1], obs[1])
    assert info2["t"][0] == info["t"][0] + 1
    _, info3 = env.reset(options={"reset_mask": [False, True]})
    assert info3["t"].tolist() == [info2["t"][0], 0] and info3["failure"][1] == ""


def test_bad_actions_raise_without_changing_state() -> None:
    env = _env()
    env.reset(seed=3)
    good = env.expert_action()
    x_before = env.sim.state.x.copy()
    for bad, match in [
        (good[:2], r"shape \(3, 2\)"),
        (
            np.where([[False, False], [True, False], [False, False]], np.nan, good),
            r"actions\[:, 0\] \(curvature\).*\[1\]",
        ),
        (np.where([[False, False], [False, False], [False, True]], 35.0, good), r"target speed.*\[0, 20\]"),
        (np.where([[False, False], [False, False], [False, True]], -1.0, good), "target speed"),
        (np.where([[True, False], [False, False], [False, False]], 0.5, good), "curvature"),
    ]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
        assert np.array_equal(env.sim.state.x, x_before)
    with pytest.raises(ValueError, match="num_envs"):
        DriveWorld(ROWS, num_envs=0)
    with pytest.raises(ValueError, match="autoreset"):
        DriveWorld(ROWS, num_envs=1, autoreset="same_step")
    with pytest.raises(ValueError, match="season"):
        DriveWorld(["rural-autumn-dry-day-car"], num_envs=1)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"speed": 3})


def test_nan_action_fails_only_its_env() -> None:
    clean, poisoned = _env(invalid_action="fail"), _env(invalid_action="fail")
    clean.reset(seed=4)
    poisoned.reset(seed=4)
    for k in range(4):
        action = clean.expert_action()
        obs_c, _, term_c, _, info_c = clean.step(action)
        bad = action.copy()
        if k == 1:
            bad[1] = np.nan
        obs_p, reward_p, term_p, _, info_p = poisoned.step(bad)
        if k == 1:
            assert term_p[1] and info_p["failure"][1] == "invalid_action" and reward_p[1] == 0.0
        for e in (0, 2):  # the other envs are unaffected, bit for bit
            assert np.array_equal(obs_c[e], obs_p[e]) and info_c["ego"]["x"][e] == info_p["ego"]["x"][e]
    assert np.isfinite(poisoned.sim.state.x).all()


def test_steer_accel_actions() -> None:
    env = _env(num_envs=1, action_type="steer_accel")
    env.reset(seed=0)
    assert env.single_action_space.high[0] == pytest.approx(env.sim.config.vehicle.max_steer_rad)
    _, _, _, _, info = env.step(np.asarray([[0.0, 1.0]]))
    assert info["ego"]["speed"][0] == pytest.approx(10.1)
    with pytest.raises(ValueError, match="expert_action"):
        env.expert_action()


def test_expert_can_ignore_obstacles_per_env() -> None:
    """Lane following for the chosen envs only: the same action until an obstacle matters, then not."""
    env = DriveWorld([PAPER_SCENARIOS["ID"]], num_envs=4, height=32, width=48, horizon_s=8.0)
    env.reset(seed=[1_000_000 + i for i in range(4)])
    ignore = np.array([True, False, True, False])
    differed = np.zeros(4, dtype=bool)
    for _ in range(80):
        action = env.expert_action()
        lane_only = env.expert_action(ignore_obstacles=ignore)
        assert np.array_equal(lane_only[~ignore], action[~ignore])
        avoiding = env.sim.maneuver() == 1  # MANEUVERS[1] == "avoidance"
        differed |= ~np.isclose(lane_only[:, 0], action[:, 0]) & avoiding
        env.step(action)
    assert differed[ignore].any() and not differed[~ignore].any()
    with pytest.raises(ValueError, match="ignore_obstacles"):
        env.expert_action(ignore_obstacles=np.ones(3, dtype=bool))


def test_info_names_the_nearest_obstacle_not_yet_passed() -> None:
    env = DriveWorld([PAPER_SCENARIOS["ID"]], num_envs=2, height=32, width=48, horizon_s=20.0)
    _, info = env.reset(seed=[1_000_000, 1_000_001])
    sim = env.sim
    obstacles = sim.world.obstacles
    _, centre = sim.road_pose()
    first = obstacles.s[:, 0]  # obstacles are placed in order along the road
    assert obstacles.valid[:, 0].all()
    np.testing.assert_allclose(info["ego"]["obstacle_ahead_m"], first - centre.s)
    np.testing.assert_allclose(info["ego"]["obstacle_gap_m"], obstacles.d[:, 0] - centre.d)
    # The expert drives past the first obstacle: once their footprints no longer overlap along the
    # road, the nearest obstacle not yet passed is the second one (or none).
    passed = np.zeros(2, dtype=bool)
    while not passed.all():
        _, _, terminated, truncated, info = env.step(env.expert_action())
        assert not terminated.any() and not truncated.any()
        _, centre = sim.road_pose()
        clear = first - centre.s < -(obstacles.length[:, 0] + sim.config.vehicle.length_m) / 2
        for i in np.flatnonzero(clear & ~passed):
            second = obstacles.s[i, 1] - centre.s[i] if obstacles.valid[i, 1] else np.nan
            np.testing.assert_allclose(info["ego"]["obstacle_ahead_m"][i], second)
        passed |= clear
