"""Closed-loop and replay bookkeeping against scripted envs (the world's own tests cover the world)."""

from __future__ import annotations

import multiprocessing

import numpy as np
import pytest
import torch

from da_engine.evaluate import EvaluationCancelled, bootstrap_interval, closed_loop, replay
from da_engine.policy.data import FeatureSet
from da_engine.policy.featurizers import PixelFeaturizer
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.world import PAPER_SCENARIOS
from da_engine.world.env import DriveWorld


@pytest.fixture
def run(fakes):
    """closed_loop of the probe policy on one scripted scenario of 1 s = 10 control steps."""

    def go(env_factory, trials=4, horizon_s=1.0, featurizer=None, **kwargs):
        return closed_loop(
            fakes.ProbePolicy(),
            featurizer or fakes.MeanColourFeaturizer(),
            ["rural-summer-dry-day-car"],
            trials=trials,
            horizon_s=horizon_s,
            control_hz=10.0,
            env_factory=env_factory,
            **kwargs,
        )

    return go


def test_soft_success_is_steps_to_first_failure_over_horizon(run, make_env) -> None:
    factory = make_env(failures={0: (3, "off_lane"), 1: (10, "collision"), 3: (1, "off_lane")})
    result = run(factory).scenarios[0]
    np.testing.assert_allclose(result.soft_success, [0.2, 0.9, 1.0, 0.0])  # (k - 1) / T
    assert result.failure_step.tolist() == [3, 10, 0, 1]
    assert result.failure_reason.tolist() == ["off_lane", "collision", "", "off_lane"]
    assert result.mean == pytest.approx(0.525)
    assert result.success_rate == pytest.approx(0.25)  # a failure at the last step is still a failure
    assert result.failures_by_reason == {"off_lane": 2, "collision": 1}


def test_later_failures_and_early_truncation_do_not_count(run, make_env) -> None:
    # env 0 fails at 2 and (autoreset) keeps failing; env 1 is truncated at 4 without failing, then fails.
    factory = make_env(failures={0: (2, "heading"), 1: (6, "collision")}, truncate_at={1: 4})
    result = run(factory, trials=2).scenarios[0]
    np.testing.assert_allclose(result.soft_success, [0.1, 1.0])
    assert result.failures_by_reason == {"heading": 1}


def test_failure_is_attributed_to_the_maneuver_at_the_failure_step(run, make_env) -> None:
    factory = make_env(
        failures={0: (2, "off_lane"), 1: (5, "collision"), 2: (7, "collision")}, avoidance_from=5
    )
    result = run(factory, trials=3)
    assert result.scenarios[0].failure_maneuver.tolist() == ["lane_stable", "avoidance", "avoidance"]
    assert result.failures_by_maneuver == {"lane_stable": 1, "avoidance": 2, "recovery": 0}
    summary = result.to_dict()
    assert summary["failures_by_maneuver"]["avoidance"] == 2
    assert summary["scenarios"][0]["per_trial"]["failure_step"] == [2, 5, 7]


def test_trials_step_in_lockstep_and_only_live_trials_are_featurized(run, make_env, fakes) -> None:
    factory = make_env(failures={0: (2, "off_lane"), 1: (3, "off_lane")})
    featurizer = fakes.MeanColourFeaturizer()
    result = run(factory, trials=3, featurizer=featurizer)
    env = factory.created[0]
    assert env.reset_seed == [0, 1, 2] and env.closed
    assert featurizer.batch_sizes == [3, 3, 2] + [1] * 7  # one batched call per control step
    assert len(env.actions) == 10 and result.scenarios[0].seeds.tolist() == [0, 1, 2]


def test_stops_early_when_every_trial_has_ended(run, make_env) -> None:
    factory = make_env(failures={0: (2, "off_lane"), 1: (4, "off_lane")})
    run(factory, trials=2, horizon_s=20.0)
    assert len(factory.created[0].actions) == 4


def test_latent_transform_runs_between_featurizer_and_policy(run, make_env) -> None:
    seen: list[tuple[int, ...]] = []

    def brighten(features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        assert isinstance(generator, torch.Generator)
        seen.append(tuple(features.shape))
        return features + 1.0

    plain = run(make_env(), trials=2, record=True)
    shifted = run(make_env(), trials=2, record=True, latent_transform=brighten)
    assert seen == [(2, 2, 2, 3)] * 10
    delta = shifted.scenarios[0].rollout.actions - plain.scenarios[0].rollout.actions
    np.testing.assert_allclose(delta[..., 0], 0.1, atol=1e-6)  # curvature = grid mean / 10
    np.testing.assert_allclose(delta[..., 1], 0.0)


def test_actions_saturate_at_the_vehicle_limits(run, make_env) -> None:
    factory = make_env()
    run(factory, trials=2, latent_transform=lambda features, generator=None: features + 5.0)
    sent = np.stack(factory.created[0].actions)
    np.testing.assert_allclose(sent[..., 0], 0.2)  # curvature ~0.5 1/m asked, the space allows 0.2


def test_frames_may_come_as_an_rgb_dict(run, make_env) -> None:
    factory = make_env(failures={0: (4, "off_lane")}, obs_as_dict=True)
    np.testing.assert_allclose(run(factory, trials=2).scenarios[0].soft_success, [0.3, 1.0])


def test_latent_transform_refused_on_features_text_does_not_live_in(run, make_env) -> None:
    with pytest.raises(ValueError, match="text-aligned"):
        run(make_env(), featurizer=PixelFeaturizer(), latent_transform=lambda f, generator=None: f)


def test_recorded_rollout_shapes(run, make_env) -> None:
    rollout = run(make_env(failures={1: (3, "off_lane")}), trials=2, record=True, record_frames=1)
    rollout = rollout.scenarios[0].rollout
    assert rollout.actions.shape == (10, 2, 2) and rollout.ego["x"].shape == (10, 2)
    assert rollout.frames.shape == (10, 1, 8, 8, 3)
    assert rollout.alive[:, 1].tolist() == [True] * 3 + [False] * 7
    assert rollout.maneuvers[0].tolist() == ["lane_stable", "lane_stable"]
    assert rollout.expert_actions is None  # a scripted env has no expert to ask


def test_cancellation_and_progress(run, make_env) -> None:
    fractions: list[float] = []
    polls = iter([False, False, True])
    with pytest.raises(EvaluationCancelled, match="step 2/10"):
        run(make_env(), should_stop=lambda: next(polls), progress=lambda p: fractions.append(p.fraction))
    assert fractions == [0.0, 0.1]
    fractions.clear()
    run(make_env(), progress=lambda p: fractions.append(p.fraction))
    assert fractions[-1] == 1.0 and fractions == sorted(fractions)


def test_several_scenarios_are_evaluated_separately(make_env, fakes) -> None:
    factory = make_env(failures={0: (5, "off_lane")})
    result = closed_loop(
        fakes.ProbePolicy(),
        fakes.MeanColourFeaturizer(),
        ["rural-summer-dry-day-car", "urban-summer-dry-night-animal"],
        trials=2,
        horizon_s=1.0,
        env_factory=factory,
    )
    assert list(result.by_scenario()) == ["rural-summer-dry-day-car", "urban-summer-dry-night-animal"]
    assert result.mean == pytest.approx(0.7) and len(factory.created) == 2
    low, high = result.interval()  # each scenario's trials resampled on their own, then averaged
    assert low <= result.mean <= high and result.to_dict()["soft_success_ci95"] == [low, high]


def test_bootstrap_interval_says_how_far_100_trials_pin_a_score_down() -> None:
    five_failures = np.r_[np.ones(95), np.full(5, 0.45)]  # Table I's ID cell: 0.9725
    low, high = bootstrap_interval([five_failures])
    assert low < 0.955 and 0.98 < high < 1.0  # 0.98 cannot be told from 0.9725 at 100 trials
    assert bootstrap_interval([five_failures]) == (low, high)  # seeded: reports are reproducible
    tight_low, tight_high = bootstrap_interval([np.tile(five_failures, 10)])
    assert low < tight_low < 0.9725 < tight_high < high  # ten times the trials, a narrower interval
    assert bootstrap_interval([np.ones(30)]) == (1.0, 1.0)
    # Groups are resampled separately and their means averaged: a clean row beside a half-failed one.
    mixed_low, mixed_high = bootstrap_interval([np.ones(50), np.r_[np.ones(25), np.zeros(25)]])
    assert mixed_low < 0.75 < mixed_high < 0.9
    for bad, match in [([], "at least one"), ([np.ones(3), []], "at least one"), ([np.ones(3)], "level")]:
        with pytest.raises(ValueError, match=match):
            bootstrap_interval(bad, level=1.0 if match == "level" else 0.95)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seed": 1_000_000}, "overlap the training"),
        ({"seed": 999_999, "trials": 2}, "overlap the training"),
        ({"horizon_s": 0.0}, "horizon_s"),
        ({"record_frames": 1}, "record_frames"),
    ],
)
def test_bad_arguments_raise(run, make_env, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        run(make_env(), **{"trials": 1, **kwargs})


def _feature_set(curvatures: list[float], maneuvers: list[str]) -> FeatureSet:
    n = len(curvatures)
    features = torch.zeros(n, 2, 2, 3)
    return FeatureSet(
        features,
        torch.tensor([[c, 10.0] for c in curvatures]),
        np.array(maneuvers),
        np.array(["rural-summer-dry-day-car"] * n),
        np.arange(n),
        True,
        {"kind": "fake"},
        (8, 8),
    )


def test_replay_agreement_per_maneuver(fakes) -> None:
    # ProbePolicy outputs curvature 0 (zero features), speed 10: agrees with the lane_stable labels only.
    data = _feature_set([0.0, 0.005, 0.05, -0.05], ["lane_stable", "lane_stable", "avoidance", "recovery"])
    result = replay(fakes.ProbePolicy(), data, curvature_tol=0.01)
    assert result.by_maneuver["lane_stable"].agreement == 1.0
    assert result.by_maneuver["avoidance"].agreement == 0.0
    assert result.by_maneuver["recovery"].curvature_mae == pytest.approx(0.05)
    assert result.overall.agreement == 0.5 and result.overall.frames == 4
    assert result.overall.change_curvature is None and result.baseline_actions is None


def test_replay_reports_change_against_the_untransformed_policy(fakes) -> None:
    data = _feature_set([0.0, 0.0, 0.05], ["lane_stable", "avoidance", "avoidance"])

    def shift(features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return features + 0.5

    result = replay(fakes.ProbePolicy(), data, shift, curvature_tol=0.01)
    assert result.by_maneuver["lane_stable"].change_curvature == pytest.approx(0.05)
    assert result.by_maneuver["lane_stable"].agreement_change == -1.0
    assert result.by_maneuver["avoidance"].agreement_change == 0.0  # one frame lost, one gained
    assert result.overall.change_speed == 0.0
    assert result.to_dict()["by_maneuver"]["avoidance"]["frames"] == 2


def test_real_latent_transform_on_real_patch_features(make_env) -> None:
    """The hook with `da_engine.latent` + `dense`: describing the scene by text changes the actions."""
    from da_engine.latent import ConceptBank, CrossModalTransform
    from da_engine.models import load_model
    from da_engine.policy.featurizers import build_featurizer
    from da_engine.policy.network import DrivingPolicy, PolicyConfig

    model = load_model("random:clip-tiny")
    featurizer = build_featurizer("ours", model)
    torch.manual_seed(0)
    policy = DrivingPolicy(PolicyConfig(in_dim=model.embed_dim, grid=(2, 2), dim=16, depth=1, heads=2))
    # Untrained outputs are O(1) in normalised units: scale them below the actuator limits, or both runs
    # would saturate to the same clipped actions and the comparison could not see the edit.
    policy.action_std.fill_(0.01)
    transform = CrossModalTransform(ConceptBank.from_model(model, ["road", "tree", "sky"]), threshold=None)

    def go(latent_transform):
        return (
            closed_loop(
                policy,
                featurizer,
                ["ID"],
                trials=2,
                horizon_s=0.3,
                latent_transform=latent_transform,
                env_factory=make_env(frame_size=(32, 32)),
                record=True,
            )
            .scenarios[0]
            .rollout.actions
        )

    plain, described = go(None), go(transform)
    assert not np.allclose(plain, described)
    np.testing.assert_allclose(go(transform), described)  # same seed, same edit


def _probe_in_drive_world(fakes, trials: int, horizon_s: float, **kwargs):
    """The probe policy in the real DriveWorld (ID, 32x48 frames): one scenario's result."""
    return closed_loop(
        fakes.ProbePolicy(),
        fakes.MeanColourFeaturizer(),
        ["ID"],
        trials=trials,
        horizon_s=horizon_s,
        frame_size=(32, 48),
        **kwargs,
    ).scenarios[0]


def test_rollout_records_what_the_expert_would_have_commanded(fakes) -> None:
    rollout = _probe_in_drive_world(fakes, trials=2, horizon_s=0.5, record=True).rollout
    assert rollout.expert_actions.shape == rollout.actions.shape == (5, 2, 2)
    assert {"obstacle_ahead_m", "obstacle_gap_m"} <= set(rollout.ego)
    env = DriveWorld([PAPER_SCENARIOS["ID"]], num_envs=2, height=32, width=48, horizon_s=0.5)
    env.reset(seed=[0, 1])
    np.testing.assert_allclose(rollout.expert_actions[0], env.expert_action())  # the first state's
    env.step(rollout.actions[0])
    np.testing.assert_allclose(rollout.expert_actions[1], env.expert_action())  # where the policy led


def test_shards_drive_the_same_trials_as_one_batch(fakes) -> None:
    """Trial i is the same episode whatever the sharding: same failures, same steps, trial order kept."""

    one, two = (_probe_in_drive_world(fakes, trials=5, horizon_s=4.0, shards=shards) for shards in (1, 2))
    assert (one.failure_step > 0).any() and len(set(one.failure_step.tolist())) > 1  # a test that can fail
    assert two.seeds.tolist() == one.seeds.tolist() == [0, 1, 2, 3, 4]
    assert two.failure_step.tolist() == one.failure_step.tolist()
    assert two.failure_reason.tolist() == one.failure_reason.tolist()
    np.testing.assert_allclose(two.soft_success, one.soft_success)


def test_each_shard_has_its_own_env_and_threads_and_they_step_together(run, make_env, fakes) -> None:
    threads_seen: set[int] = set()

    class ThreadCountingFeaturizer(fakes.MeanColourFeaturizer):
        def __call__(self, frames):
            threads_seen.add(torch.get_num_threads())
            return super().__call__(frames)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        factory = make_env(failures={0: (3, "off_lane")})
        featurizer = ThreadCountingFeaturizer()
        result = run(factory, trials=5, featurizer=featurizer, shards=2)
        assert torch.get_num_threads() == 2  # the caller's setting survives the pool
    finally:
        torch.set_num_threads(before)
    first, second = factory.created
    assert (first.num_envs, second.num_envs) == (3, 2)
    assert first.reset_seed == [0, 1, 2] and second.reset_seed == [3, 4]
    assert first.closed and second.closed
    assert len(first.actions) == len(second.actions) == 10
    # Env 0 of each shard is scripted to fail at step 3: trials 0 and 3.
    assert result.scenarios[0].failure_step.tolist() == [3, 0, 0, 3, 0]
    assert threads_seen == {1}


def test_sharded_run_can_be_cancelled_and_closes_every_env(run, make_env) -> None:
    polls = iter([False, True])
    factory = make_env()
    with pytest.raises(EvaluationCancelled, match="step 1/10"):
        run(factory, trials=4, shards=2, should_stop=lambda: next(polls))
    assert [env.closed for env in factory.created] == [True, True]


def _pixel_policy() -> DrivingPolicy:
    """A random CNN policy on 32x48 pixels (library classes only: shard processes must unpickle it).
    Its actions depend on the frame, so trials fail at different steps."""
    torch.manual_seed(0)
    config = PolicyConfig(in_dim=3, grid=(32, 48), stem="cnn", dim=8, depth=1, heads=2, cnn_channels=(4,))
    policy = DrivingPolicy(config)
    with torch.no_grad():
        policy.action_mean.copy_(torch.tensor([0.0, 10.0]))  # 10 m/s, steering of a few 0.01 1/m
        policy.action_std.copy_(torch.tensor([0.03, 1.0]))  # every trial leaves the lane in 2.6-3 s
    return policy.eval()


def _pixel_run(**kwargs):
    return closed_loop(
        _pixel_policy(),
        PixelFeaturizer(),
        ["ID", "RWSDC"],
        trials=5,
        horizon_s=4.0,
        frame_size=(32, 48),
        **kwargs,
    )


def test_shard_processes_drive_the_same_trials_as_one_batch() -> None:
    one = _pixel_run()
    steps = [step for scenario in one.scenarios for step in scenario.failure_step.tolist()]
    assert len(set(steps)) > 2  # trials fail at different steps: a mix-up of trials can fail the test
    for shards in (2, 3):
        sharded = _pixel_run(shards=shards, shard_workers="processes")
        assert multiprocessing.active_children() == []  # the call ends its processes
        for ours, theirs in zip(sharded.scenarios, one.scenarios, strict=True):
            assert ours.seeds.tolist() == theirs.seeds.tolist() == [0, 1, 2, 3, 4]
            assert ours.failure_step.tolist() == theirs.failure_step.tolist()
            assert ours.failure_reason.tolist() == theirs.failure_reason.tolist()
            assert ours.failure_maneuver.tolist() == theirs.failure_maneuver.tolist()


def test_shard_processes_take_models_of_more_tensors_than_one_message_passes() -> None:
    # Each shared tensor travels as a file descriptor, and a process's start passes at most 252 of them
    # (`mini` once its text tower has embedded a word holds more). Here: about 400 tensors.
    torch.manual_seed(0)
    config = PolicyConfig(in_dim=3, grid=(32, 48), stem="cnn", dim=8, depth=32, heads=2, cnn_channels=(4,))
    policy = DrivingPolicy(config).eval()
    assert len(policy.state_dict()) > 300
    run = {"trials": 2, "horizon_s": 1.0, "frame_size": (32, 48)}
    one = closed_loop(policy, PixelFeaturizer(), ["ID"], **run)
    sharded = closed_loop(policy, PixelFeaturizer(), ["ID"], shards=2, shard_workers="processes", **run)
    assert sharded.scenarios[0].failure_step.tolist() == one.scenarios[0].failure_step.tolist()
    np.testing.assert_array_equal(sharded.scenarios[0].soft_success, one.scenarios[0].soft_success)
    assert multiprocessing.active_children() == []


def test_an_error_in_a_shard_process_is_raised_here_and_ends_every_process() -> None:
    with pytest.raises(ValueError, match=r"policy input must have shape \(B, 32, 48, 3\)") as raised:
        closed_loop(
            _pixel_policy(),
            PixelFeaturizer(),
            ["ID"],
            trials=4,
            frame_size=(48, 64),
            shards=2,
            shard_workers="processes",
        )
    assert any("raised in closed_loop shard process" in note for note in raised.value.__notes__)
    assert multiprocessing.active_children() == []


def test_a_process_sharded_run_can_be_cancelled_and_ends_every_process() -> None:
    polls = iter([False, False, True])
    progress: list[int] = []
    with pytest.raises(EvaluationCancelled, match="step 2/40"):
        _pixel_run(
            shards=2,
            shard_workers="processes",
            should_stop=lambda: next(polls),
            progress=lambda p: progress.append(p.step),
        )
    assert progress == [0, 1]  # callbacks run in the caller's process, before every control step
    assert multiprocessing.active_children() == []


def test_a_shard_process_that_dies_is_reported_by_name() -> None:
    def kill_the_shards(progress) -> None:
        if progress.step == 2:
            for process in multiprocessing.active_children():
                process.kill()

    with pytest.raises(RuntimeError, match=r"shard process closed_loop-shard-\d died \(exit code -9\)"):
        _pixel_run(shards=2, shard_workers="processes", progress=kill_the_shards)
    assert multiprocessing.active_children() == []


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"shards": 0}, r"shards must be an int in \[1, trials=2\]"),
        ({"shards": 3}, r"shards must be an int in \[1, trials=2\]"),
        ({"shards": 2, "record": True}, "record needs shards=1"),
        ({"shards": 2, "shard_workers": "fork"}, "shard_workers must be 'threads' or 'processes'"),
    ],
)
def test_bad_shards_raise(run, make_env, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        run(make_env(), trials=2, **kwargs)
