"""The policy stack on the real DriveWorld: data collection, the CLI and closed-loop bookkeeping."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from da_engine.evaluate import closed_loop, drive_world_factory
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts, collect_policy_rollouts
from da_engine.policy.data import FeatureSet
from da_engine.policy.featurizers import PixelFeaturizer
from da_engine.policy.gate import ROADSIDE_WORDS
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.policy.train import main as train_main
from da_engine.world.expert import ExpertConfig

SMALL = CollectConfig(horizon_s=1.0, frame_size=(32, 48), batch_envs=2)

# A training run small enough for a test: one episode each, half a second, one epoch, a tiny head.
TINY_TRAINING = ("--train-episodes", "1", "--val-episodes", "1", "--horizon", "0.5", "--epochs", "1")
TINY_TRAINING += ("--dim", "16", "--depth", "1", "--heads", "2")


def test_collection_is_deterministic_and_labelled() -> None:
    first = collect_expert_rollouts("ID", [1_000_000, 1_000_001], SMALL)
    again = collect_expert_rollouts("ID", [1_000_000, 1_000_001], SMALL)
    assert first.fingerprint() == again.fingerprint()
    assert first.frames.shape == (10, 32, 48, 3)  # 2 episodes x 10 steps, every 2nd step recorded
    assert first.episodes.tolist() == [1_000_000] * 5 + [1_000_001] * 5
    assert set(first.maneuvers) <= {"lane_stable", "avoidance", "recovery"}
    assert (first.actions[:, 1] > 0).all() and first.scenarios[0] == "rural-summer-dry-day-car"


def _steer_left_policy(frame_size: tuple[int, int]) -> DrivingPolicy:
    """Ignores its input and always asks for curvature 0.15 1/m at 10 m/s: it leaves the lane."""
    policy = DrivingPolicy(
        PolicyConfig(in_dim=3, grid=frame_size, stem="cnn", dim=8, depth=1, heads=2, cnn_channels=(4,))
    )
    torch.nn.init.zeros_(policy.action_head[-1].weight)
    with torch.no_grad():
        policy.action_head[-1].bias.copy_(torch.tensor([0.15, 0.0]))
        policy.action_mean.copy_(torch.tensor([0.0, 10.0]))
    return policy.eval()


def test_dagger_rollouts_are_driven_by_the_policy_and_labelled_by_the_expert() -> None:
    config = CollectConfig(horizon_s=4.0, frame_size=(32, 48), batch_envs=2, frame_stride=1)
    seeds = [1_000_000, 1_000_001]
    policy = _steer_left_policy((32, 48))
    driven = collect_policy_rollouts(policy, PixelFeaturizer(), "ID", seeds, config, expert_prob=0.0)
    assert len(driven) < 80  # both episodes leave the lane before the 40-step horizon
    assert (driven.actions[-5:, 0] < 0.1).all()  # labels are the expert's corrections, not the policy's 0.15
    expert = collect_policy_rollouts(policy, PixelFeaturizer(), "ID", seeds, config, expert_prob=1.0)
    assert len(expert) == 80
    with pytest.raises(ValueError, match="expert_prob"):
        collect_policy_rollouts(policy, PixelFeaturizer(), "ID", seeds, config, expert_prob=1.5)


def test_a_redrive_replays_one_batch_position_and_can_record_the_executed_action() -> None:
    # What docs/policy/experiments/successful_variants.py relies on: a hard episode of a 2-env batch is
    # driven again alone, by another driver, and labelled with what that driver executed.
    from da_engine.policy.collect import collect_batch, drive_world

    seeds = [1_000_000, 1_000_001]
    batch = collect_expert_rollouts("ID", seeds, SMALL)
    second = batch.episodes == seeds[1]

    def expert(step):
        return step.expert

    alone = collect_batch(drive_world("ID", 1, SMALL), seeds[1:], SMALL, expert, env_index=[1])[0]
    np.testing.assert_array_equal(alone.frames[0], batch.frames[second][0])  # the same start

    def steer_left(step):
        return np.tile(np.float32([0.15, 10.0]), (len(step.frames), 1))

    left = collect_batch(
        drive_world("ID", 1, SMALL), seeds[1:], SMALL, steer_left, env_index=[1], label_executed=True
    )[0]
    np.testing.assert_array_equal(left.frames[0], batch.frames[second][0])
    np.testing.assert_allclose(left.actions, np.tile([0.15, 10.0], (len(left), 1)))
    assert not np.array_equal(left.frames[-1], alone.frames[-1])  # it drove elsewhere


def test_soft_success_agrees_with_the_worlds_own_progress() -> None:
    """A crude policy (always steer hard left) fails; our (k - 1) / T must match DriveWorld's count."""
    envs = []

    def factory(*args):
        envs.append(drive_world_factory(*args))
        return envs[-1]

    policy = _steer_left_policy((32, 48))
    result = closed_loop(
        policy, PixelFeaturizer(), ["ID"], trials=3, horizon_s=4.0, frame_size=(32, 48), env_factory=factory
    )
    trials = result.scenarios[0]
    world = envs[0]
    final = world.step(np.zeros((3, 2)))[-1]  # frozen envs report their final progress
    np.testing.assert_allclose(trials.soft_success, final["progress"])
    assert (trials.failure_step > 0).all() and trials.mean < 1.0
    assert sum(trials.failures_by_reason.values()) == 3


def test_training_command_writes_a_loadable_checkpoint(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    out = tmp_path / "ckpt"
    argv = [
        "--method",
        "no_fm",
        "--train-episodes",
        "2",
        "--val-episodes",
        "1",
        "--horizon",
        "0.5",
        "--epochs",
        "1",
        "--dim",
        "16",
        "--depth",
        "1",
        "--heads",
        "2",
        "--out",
        str(out),
    ]
    train_main(argv)
    loaded = load_policy(out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["command"].startswith("python -m da_engine.policy.train --method no_fm")
    assert manifest["data"]["train_seeds"] == [1_000_000, 1_000_002] and manifest["data_seed"] == 0
    assert manifest["data"]["val_seeds"] == [2_000_000, 2_000_001] and "val_loss" in manifest["metrics"]
    assert loaded.frame_size == (96, 160) and loaded.method == "no_fm"
    assert [epoch["epoch"] for epoch in manifest["history"]] == [1.0]  # the learning curve, per epoch
    train_main(argv)  # the second run reuses the recorded rollouts and the feature cache
    assert len(list((tmp_path / "work" / "rollouts").glob("*.npz"))) == 2
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "policy.safetensors"]
    # Another start perturbation is other data: recorded anew, and the manifest says which.
    assert json.loads((out / "manifest.json").read_text())["data"]["collect"]["start_lateral_m"] == 1.0
    train_main([*argv, "--start-lateral", "0"])
    assert json.loads((out / "manifest.json").read_text())["data"]["collect"]["start_lateral_m"] == 0.0
    assert len(list((tmp_path / "work" / "rollouts").glob("*.npz"))) == 4
    train_main([*argv, "--dagger-rounds", "1", "--dagger-episodes", "1", "--dagger-epochs", "1"])
    manifest = json.loads((out / "manifest.json").read_text())
    (round_one,) = manifest["dagger"]["rounds"]
    assert round_one["seeds"] == [1_000_002, 1_000_003]  # the next training seeds, never validation ones
    assert manifest["data"]["train_samples"] == 2 * 3 + round_one["frames"]
    # Continuing an --init's DAgger: the rounds it drove are skipped, so no training seed is driven twice.
    train_main([*argv, "--dagger-rounds", "1", "--dagger-episodes", "1", "--dagger-skip-episodes", "3"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["dagger"]["rounds"][0]["seeds"] == [1_000_005, 1_000_006]
    assert manifest["dagger"]["skip_episodes"] == 3
    with pytest.raises(ValueError, match="--dagger-skip-episodes"):
        train_main([*argv, "--dagger-skip-episodes", "-1"])
    # The auxiliary obstacle loss: label maps recorded (new rollouts), the head trained and scored.
    train_main([*argv, "--obstacle-loss", "1", "--dagger-rounds", "1", "--dagger-episodes", "1"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["policy_config"]["obstacle_head"] and manifest["data"]["collect"]["record_obstacles"]
    assert manifest["train_config"]["obstacle_loss_weight"] == 1.0
    assert "train_obstacle_loss" in manifest["metrics"] and "val_obstacle_recall" in manifest["metrics"]
    assert load_policy(out).policy.obstacle_head is not None
    # --epochs 0: no behaviour cloning, the --init checkpoint drives the first DAgger round as it is.
    started = load_policy(out).manifest["sha256"]
    again = tmp_path / "dagger_only"
    dagger_only = ["--epochs", "0", "--init", str(out), "--dagger-rounds", "1", "--dagger-episodes", "1"]
    dagger_only += ["--dagger-epochs", "2"]
    capsys.readouterr()
    train_main([*argv[:-1], str(again), "--obstacle-loss", "1", *dagger_only])
    assert "(behaviour cloning" not in capsys.readouterr().out  # only the round's checkpoint is written
    manifest = json.loads((again / "manifest.json").read_text())
    assert manifest["stage"] == "dagger round 1/1" and manifest["init"]["sha256"] == started
    assert [epoch["epoch"] for epoch in manifest["history"]] == [1.0, 2.0]  # --dagger-epochs, no BC epoch
    with pytest.raises(ValueError, match="--epochs 0 skips behaviour cloning"):
        train_main([*argv, "--epochs", "0"])
    # --self-distill learns an --init checkpoint's own actions; --train-only freezes all but the named.
    distilled = tmp_path / "distilled"
    distill = ["--init", str(out), "--self-distill", "--train-only", "action_head", "--weight-decay", "0"]
    train_main([*argv[:-1], str(distilled), "--obstacle-loss", "1", *distill])
    manifest = json.loads((distilled / "manifest.json").read_text())
    assert manifest["train_config"]["self_distill"]
    assert manifest["train_config"]["trainable"] == ["action_head"]
    before, after = load_policy(out).policy, load_policy(distilled).policy
    moved = [name for name, p in after.named_parameters() if not torch.equal(p, before.get_parameter(name))]
    assert moved and all(name.startswith("action_head.") for name in moved)
    with pytest.raises(ValueError, match="--self-distill"):
        train_main([*argv, "--self-distill"])
    # --teacher: the targets are another checkpoint's actions; the manifest names whose.
    taught = tmp_path / "taught"
    train_main([*argv[:-1], str(taught), "--obstacle-loss", "1", *distill, "--teacher", str(distilled)])
    teacher_entry = json.loads((taught / "manifest.json").read_text())["teacher"]
    assert teacher_entry["sha256"] == load_policy(distilled).manifest["sha256"]
    with pytest.raises(ValueError, match="--teacher's actions are the targets of --self-distill"):
        train_main([*argv, "--teacher", str(distilled)])
    # DAgger under self-distillation: the visited states' expert labels teach only the named maneuvers.
    mixed = tmp_path / "mixed"
    train_main(
        [*argv[:-1], str(mixed), "--obstacle-loss", "1", "--self-distill", "--expert-maneuvers", "avoidance"]
        + dagger_only
    )
    manifest = json.loads((mixed / "manifest.json").read_text())
    assert manifest["stage"] == "dagger round 1/1" and manifest["train_config"]["expert_maneuvers"] == [
        "avoidance"
    ]
    with pytest.raises(ValueError, match="DAgger rounds only with --expert-maneuvers"):
        train_main([*argv[:-1], str(mixed), "--obstacle-loss", "1", "--self-distill", *dagger_only])
    # --obstacle-channel: the --init weights plus a channel that starts silent; refused without a head.
    channelled = tmp_path / "channelled"
    train_main(
        [*argv[:-1], str(channelled), "--obstacle-loss", "1", "--init", str(out), "--obstacle-channel"]
    )
    policy = load_policy(channelled).policy
    assert policy.config.obstacle_channel and policy.obstacle_embedding is not None
    with pytest.raises(ValueError, match="--obstacle-channel reads the obstacle head"):
        train_main([*argv, "--obstacle-channel"])
    # --memory-steps: the channelled weights plus a memory that starts silent and trains, its samples'
    # recovery labels kept only away from passes; refused without a head and with DAgger rounds.
    remembering = tmp_path / "remembering"
    memory = [
        "--memory-steps",
        "4",
        "--self-distill",
        "--expert-maneuvers",
        "recovery",
        "--expert-skips-passes",
        "4",
    ]
    train_main([*argv[:-1], str(remembering), "--obstacle-loss", "1", "--init", str(channelled), *memory])
    loaded = load_policy(remembering)
    assert loaded.policy.config.memory_steps == 4 and loaded.policy.memory_proj is not None
    assert loaded.manifest["train_config"]["expert_skips_passes_steps"] == 4
    assert loaded.manifest["train_config"]["steps_per_sample"] == 2  # the recording's frame stride
    assert float(loaded.policy.memory_proj.weight.abs().sum()) > 0
    with pytest.raises(ValueError, match="--memory-steps reads the obstacle head"):
        train_main([*argv, "--memory-steps", "4"])
    with pytest.raises(ValueError, match="--memory-steps: DAgger"):
        train_main([*argv, "--obstacle-loss", "1", "--memory-steps", "4", "--dagger-rounds", "1"])


def test_augment_requires_a_latent_transform_config(tmp_path) -> None:
    with pytest.raises(ValueError, match="--augment"):
        train_main(
            [
                "--method",
                "ours",
                "--model",
                "random:clip-tiny",
                "--augment",
                "{not json",
                "--out",
                str(tmp_path),
            ]
        )


def test_stride_reaches_the_featurizer_of_fm_methods_only(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    out = tmp_path / "ckpt"
    small = [*TINY_TRAINING, "--out", str(out)]
    train_main(["--method", "ours", "--model", "random:clip-tiny", "--stride", "8", *small])
    loaded = load_policy(out)
    assert loaded.manifest["featurizer"]["stride"] == 8
    assert loaded.featurizer().dense_kwargs == {"stride": 8}
    with pytest.raises(ValueError, match="--stride and --fovea apply to the methods ours and ivit"):
        train_main(["--method", "no_fm", "--stride", "8", *small])


def test_concepts_stem_reads_the_models_text_embeddings_of_its_words(tmp_path, monkeypatch) -> None:
    from da_engine.latent import ConceptBank
    from da_engine.models import load_model

    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    out = tmp_path / "ckpt"
    small = [*TINY_TRAINING, "--out", str(out)]
    ours = ["--method", "ours", "--model", "random:clip-tiny"]
    train_main([*ours, "--concepts", "road", "car", *small])
    policy = load_policy(out).policy
    assert policy.config.stem == "concepts" and policy.config.concepts == ("road", "car")
    bank = ConceptBank.from_model(load_model("random:clip-tiny"), ["road", "car"])
    torch.testing.assert_close(policy.stem.basis, bank.embeddings.float())
    train_main([*ours, "--concepts", "classes", *small])
    assert len(load_policy(out).policy.config.concepts) == 20  # every DriveWorld class in plain words
    with pytest.raises(ValueError, match="--concepts needs text-aligned patch features"):
        train_main(["--method", "ivit", "--model", "random:clip-tiny", "--concepts", "road", *small])
    with pytest.raises(ValueError, match="pass one"):
        train_main([*ours, "--concepts", "road", "--init", str(out), *small])


def test_late_reactions_record_the_hard_swerve_on_time_data_never_shows() -> None:
    """With late reactions the driver keeps its lane after the expert began to swerve; with the catch-up
    gain the labels then include the expert's hard swerve (|curvature| above anything its on-time plan
    asks for), which the soft expert alone does not give."""
    seeds = [1_000_000 + i for i in range(4)]
    base = CollectConfig(horizon_s=8.0, frame_size=(32, 48), batch_envs=4, frame_stride=1)
    on_time = collect_expert_rollouts("ID", seeds, base)
    late = replace(base, late_reaction_prob=1.0, late_reaction_s=(1.0, 1.0))
    soft = collect_expert_rollouts("ID", seeds, late)
    stiff = collect_expert_rollouts("ID", seeds, replace(late, expert=ExpertConfig(catch_up_freq=3.0)))
    assert (on_time.maneuvers == "avoidance").any()
    planned = np.abs(on_time.actions[:, 0]).max()
    assert np.abs(stiff.actions[:, 0]).max() > 1.3 * planned
    assert np.abs(stiff.actions[:, 0]).max() > 1.3 * np.abs(soft.actions[:, 0]).max()
    with pytest.raises(ValueError, match="late_reaction"):
        CollectConfig(late_reaction_prob=1.5)


def test_recorded_obstacle_cover_marks_the_obstacle_and_changes_nothing_else() -> None:
    seeds = [1_000_000 + i for i in range(4)]
    base = CollectConfig(horizon_s=8.0, frame_size=(32, 48), batch_envs=4, frame_stride=1)
    plain = collect_expert_rollouts("ID", seeds, base)
    marked = collect_expert_rollouts("ID", seeds, replace(base, record_obstacles=True))
    assert plain.obstacle_cover is None and marked.obstacle_cover is not None
    np.testing.assert_array_equal(marked.frames, plain.frames)  # labels are rendered beside, not into
    np.testing.assert_array_equal(marked.actions, plain.actions)
    assert marked.obstacle_cover.shape == (len(plain), 4, 6)  # 8-px cells of a 32x48 frame
    seen = marked.obstacle_cover.reshape(len(plain), -1).max(1) > 0
    avoiding = marked.maneuvers == "avoidance"
    assert avoiding.any() and seen[avoiding].mean() > 0.75  # the car avoided is in view until passed


def test_obstacle_cover_is_the_share_of_obstacle_pixels_per_cell() -> None:
    from da_engine.policy.collect import obstacle_cover
    from da_engine.world.labels import CLASS_ID

    labels = np.full((1, 16, 24), CLASS_ID["road"], dtype=np.uint8)
    labels[0, 8:16, 0:8] = CLASS_ID["car"]
    labels[0, 0:4, 16:24] = CLASS_ID["pedestrian"]
    labels[0, 8:16, 8:16] = CLASS_ID["tree"]  # scenery, not an obstacle
    assert obstacle_cover(labels)[0].tolist() == [[0, 0, 128], [255, 0, 0]]


def test_model_selection_drives_on_its_own_seeds_only(tmp_path, capsys) -> None:
    from da_engine.policy.checkpoint import save_checkpoint
    from da_engine.policy.select import main as select_main

    policy = _steer_left_policy((32, 48))
    manifest = {"method": "no_fm", "featurizer": PixelFeaturizer().to_config(), "frame_size": [32, 48]}
    save_checkpoint(tmp_path / "left", policy, manifest)
    select_main([str(tmp_path / "left"), "--trials", "2"])
    row = json.loads(capsys.readouterr().out)
    assert row["trials"] == 2 and row["success_rate"] == 0.0 and row["soft_success"] < 0.5
    assert sum(row["failures_by_maneuver"].values()) == 2
    select_main([str(tmp_path / "left"), "--trials", "3", "--shards", "1"])
    select_main([str(tmp_path / "left"), "--trials", "3", "--shards", "2"])
    one, two = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert {k: v for k, v in two.items() if k != "wall_s"} == {k: v for k, v in one.items() if k != "wall_s"}
    with pytest.raises(ValueError, match="model-selection seeds 0..1 must lie in"):
        closed_loop(policy, PixelFeaturizer(), ["ID"], 2, frame_size=(32, 48), model_selection=True)


def test_model_selection_over_several_rows_sums_them_up_as_table_one(tmp_path, capsys) -> None:
    from da_engine.policy.checkpoint import save_checkpoint
    from da_engine.policy.select import main as select_main

    manifest = {"method": "no_fm", "featurizer": PixelFeaturizer().to_config(), "frame_size": [32, 48]}
    save_checkpoint(tmp_path / "left", _steer_left_policy((32, 48)), manifest)
    with pytest.raises(SystemExit):  # a typo in a later row is caught before the first row is driven
        select_main([str(tmp_path / "left"), "--trials", "2", "--scenario", "ID", "USDDX"])
    refused = capsys.readouterr()
    assert refused.out == "" and "--scenario 'USDDX'" in refused.err
    select_main([str(tmp_path / "left"), "--trials", "2", "--scenario", "ID", "RSDDC", "USDDC"])
    id_row, rural, urban, summary = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert [r["scenario"] for r in (id_row, rural, urban)] == summary["rows"] == ["ID", "RSDDC", "USDDC"]
    assert summary["summary"] == {
        "ID": id_row["soft_success"],
        "OOD": pytest.approx((rural["soft_success"] + urban["soft_success"]) / 2, abs=1e-4),
        "rural": rural["soft_success"],
        "urban": urban["soft_success"],
    }


def test_diagnosis_shows_each_failure_beside_the_expert(tmp_path, capsys) -> None:
    from da_engine.policy.checkpoint import save_checkpoint
    from da_engine.policy.diagnose import main as diagnose_main

    policy = _steer_left_policy((32, 48))
    manifest = {"method": "no_fm", "featurizer": PixelFeaturizer().to_config(), "frame_size": [32, 48]}
    save_checkpoint(tmp_path / "left", policy, manifest)
    out = tmp_path / "report.json"
    diagnose_main([str(tmp_path / "left"), "--trials", "2", "--lead-steps", "3", "--out", str(out)])
    report = json.loads(capsys.readouterr().out)
    assert report == json.loads(out.read_text())
    assert report["failures_by_reason"] == {"heading": 2} and len(report["failures"]) == 2  # turned away
    for failure in report["failures"]:
        last = failure["steps"][-1]
        assert last["step"] == failure["failure_step"] and len(failure["steps"]) <= 3
        assert last["curvature"] == pytest.approx(0.15)
        assert last["expert_curvature"] < last["curvature"]  # the expert steers back towards the lane
    errors = [e for e in report["curvature_error_by_maneuver"].values() if e is not None]
    assert errors and min(errors) > 0.01  # far from the expert in whatever phase it drove


def test_gate_background_trains_fresh_or_puts_the_gate_in_front_of_a_checkpoint(
    tmp_path, monkeypatch
) -> None:
    from da_engine.latent import ConceptBank
    from da_engine.models import load_model
    from da_engine.policy.gate import background_words
    from da_engine.world.labels import CLASS_WORDS

    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    small = list(TINY_TRAINING)
    ours = ["--method", "ours", "--model", "random:clip-tiny"]
    plain, gated = tmp_path / "plain", tmp_path / "gated"
    # A random-init model's patches match arbitrary words: all but "road" are background here.
    not_road = [word for word in CLASS_WORDS if word != "road"]
    train_main([*ours, *small, "--gate-background", *not_road, "--out", str(plain)])
    policy = load_policy(plain).policy
    assert policy.config.gate_vocabulary == CLASS_WORDS and policy.config.gate_background == tuple(not_road)
    assert background_words(["roadside"]) == ROADSIDE_WORDS
    bank = ConceptBank.from_model(load_model("random:clip-tiny"), CLASS_WORDS)
    torch.testing.assert_close(policy.gate_basis, bank.embeddings.float())

    train_main([*ours, *small, "--out", str(plain)])
    gate = ["--gate-background", *not_road[:-1], "--gate-margin", "0.02"]
    train_main([*ours, *small, "--init", str(plain), *gate, "--out", str(gated)])
    loaded = load_policy(gated)
    assert loaded.policy.config.gate_background == tuple(not_road[:-1])
    assert loaded.policy.config.gate_margin == 0.02
    assert loaded.manifest["init"]["sha256"] == load_policy(plain).manifest["sha256"]
    keep = ["--gate-background", *not_road, "--gate-keep-obstacles", "0.7"]
    train_main([*ours, *small, "--obstacle-loss", "0.5", *keep, "--out", str(gated)])
    assert load_policy(gated).policy.config.gate_obstacle_threshold == 0.7
    with pytest.raises(ValueError, match="gate_obstacle_threshold needs the background gate and"):
        train_main([*ours, *small, *keep, "--out", str(gated)])  # no obstacle head to ask
    with pytest.raises(ValueError, match="--gate-keep-obstacles is an exception to the gate"):
        train_main([*ours, *small, "--gate-keep-obstacles", "0.7", "--out", str(gated)])
    with pytest.raises(
        ValueError, match=r"\['trees'\] are not class words; accepted: 'roadside' or words of \['sky'"
    ):
        train_main([*ours, *small, "--gate-background", "trees", "--out", str(gated)])
    with pytest.raises(ValueError, match="--gate-background needs the raw text-aligned patch features"):
        train_main(
            [
                "--method",
                "ivit",
                "--model",
                "random:clip-tiny",
                *small,
                "--gate-background",
                "tree",
                "--out",
                str(gated),
            ]
        )


def _id_feature_set(features: torch.Tensor, frame_size: tuple[int, int]) -> FeatureSet:
    """Text-aligned ID features (N, H', W', D) with zero actions, as a FeatureSet."""
    n = len(features)
    return FeatureSet(
        features=features,
        actions=torch.zeros(n, 2),
        maneuvers=np.array(["lane_stable"] * n),
        scenarios=np.array(["ID"] * n),
        episodes=np.zeros(n, dtype=np.int64),
        text_aligned=True,
        featurizer={},
        frame_size=frame_size,
    )


def test_a_gated_checkpoint_keeps_its_weights_and_starts_from_the_mean_background_tokens() -> None:
    from da_engine.models import load_model
    from da_engine.policy.gate import add_background_gate

    torch.manual_seed(0)
    start = DrivingPolicy(PolicyConfig(in_dim=24, grid=(2, 3), dim=16, depth=1, heads=2)).eval()
    features = torch.nn.functional.normalize(torch.randn(10, 2, 3, 24), dim=-1)
    train = _id_feature_set(features, (32, 48))
    model = load_model("random:clip-tiny")
    gated = add_background_gate(start, ["grass", "tree", "road"], 0.0, model, train).eval()
    for name, value in start.state_dict().items():
        torch.testing.assert_close(gated.state_dict()[name], value)
    mask = gated.background_mask(features)
    assert mask.any()
    tokens = start.stem(features)  # (10, 6, dim)
    for position in range(6):
        chosen = mask[:, position]
        expected = tokens[chosen, position].mean(0) if chosen.any() else tokens[mask].mean(0)
        torch.testing.assert_close(gated.background_token[position].detach(), expected)


def test_gate_cli_gives_a_checkpoint_the_gate_without_changing_its_weights(tmp_path, monkeypatch) -> None:
    from da_engine.policy.gate import main as gate_main
    from da_engine.world.labels import CLASS_WORDS

    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    small = list(TINY_TRAINING)
    plain, gated = tmp_path / "plain", tmp_path / "gated"
    train_main(["--method", "ours", "--model", "random:clip-tiny", *small, "--out", str(plain)])
    not_road = [word for word in CLASS_WORDS if word != "road"]  # random-init: see the test above
    gate_main(
        [str(plain), "--out", str(gated), "--background", *not_road, "--margin", "0", "--episodes", "1"]
    )
    source, loaded = load_policy(plain), load_policy(gated)
    assert loaded.policy.config.gate_background == tuple(not_road) and loaded.policy.config.gate_margin == 0
    for name, value in source.policy.state_dict().items():
        torch.testing.assert_close(loaded.policy.state_dict()[name], value)
    assert loaded.manifest["source"]["sha256"] == source.manifest["sha256"]
    assert loaded.manifest["gate"]["mean_over"]["seeds"][0] == 1_000_000  # a training seed
    assert loaded.manifest["command"].startswith("python -m da_engine.policy.gate ")
    with pytest.raises(ValueError, match="already has a background gate"):
        gate_main([str(gated), "--out", str(tmp_path / "twice"), "--episodes", "1"])
    with pytest.raises(
        ValueError, match="gate_obstacle_threshold needs the background gate and the obstacle head"
    ):
        gate_main(
            [str(plain), "--out", str(tmp_path / "blind"), "--keep-obstacles", "0.5", "--episodes", "1"]
        )
    with pytest.raises(ValueError, match="episodes: expected >= 1"):
        gate_main([str(plain), "--out", str(tmp_path / "none"), "--episodes", "0"])


def test_drift_cli_gives_a_checkpoint_drift_removal_without_changing_its_weights(
    tmp_path, monkeypatch
) -> None:
    from da_engine.policy.drift import main as drift_main

    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    small = list(TINY_TRAINING)
    plain, drifting = tmp_path / "plain", tmp_path / "drifting"
    train_main(["--method", "ours", "--model", "random:clip-tiny", *small, "--out", str(plain)])
    drift_main([str(plain), "--out", str(drifting), "--pairs", "day:night", "rural:urban", "--episodes", "1"])
    source, loaded = load_policy(plain), load_policy(drifting)
    policy = loaded.policy
    assert policy.config.drift_pairs == ("day:night", "rural:urban")
    for name, value in source.policy.state_dict().items():
        torch.testing.assert_close(policy.state_dict()[name], value)
    basis = policy.drift_basis
    torch.testing.assert_close(basis @ basis.T, torch.eye(2))  # orthonormal directions
    assert policy.drift_id_mean.shape == (policy.config.grid[0], policy.config.in_dim)
    assert loaded.manifest["source"]["sha256"] == source.manifest["sha256"]
    assert loaded.manifest["drift"]["mean_over"]["seeds"][0] == 1_000_000  # a training seed
    assert loaded.manifest["command"].startswith("python -m da_engine.policy.drift ")
    with pytest.raises(ValueError, match="already removes drift"):
        drift_main([str(drifting), "--out", str(tmp_path / "twice"), "--episodes", "1"])
    with pytest.raises(ValueError, match="pairs take the form 'in:out'"):
        drift_main([str(plain), "--out", str(tmp_path / "bad"), "--pairs", "night", "--episodes", "1"])
    with pytest.raises(ValueError, match="linearly dependent"):
        drift_main([str(plain), "--out", str(tmp_path / "same"), "--pairs", "a:b", "b:a", "--episodes", "1"])


@pytest.mark.parametrize("words", [ROADSIDE_WORDS, ("road",)])
def test_features_matching_are_unexcluded_patches_whose_best_word_is_one_of_the_words(words) -> None:
    from da_engine.latent import ConceptBank
    from da_engine.models import load_model
    from da_engine.policy.gate import features_matching
    from da_engine.policy.network import wins_by_margin
    from da_engine.world.labels import CLASS_WORDS

    model = load_model("random:clip-tiny")
    dim = model.encode_text(["road"]).shape[-1]
    basis = ConceptBank.from_model(model, CLASS_WORDS).embeddings
    # Half the patches are noisy copies of the words' text embeddings, so every word set has matches.
    wanted = basis[[CLASS_WORDS.index(w) for w in words]]
    features = torch.nn.functional.normalize(torch.randn(12, 2, 3, dim), dim=-1)
    copies = wanted[torch.randint(len(wanted), (12, 1, 3))] + 0.01 * torch.randn(12, 1, 3, dim)
    features[:, 1:] = torch.nn.functional.normalize(copies, dim=-1)
    data = _id_feature_set(features, (16, 24))
    exclude = torch.zeros(12, 2, 3, dtype=torch.bool)
    exclude[:, 0] = True  # the top row: where "obstacles" are
    picked = features_matching(data, model, exclude, words, margin=0.0)
    matching = wins_by_margin(features, basis, torch.tensor([w in words for w in CLASS_WORDS]), 0.0)
    allowed = features[:, 1].flatten(0, 1)[matching.unflatten(1, (2, 3))[:, 1].flatten()]
    assert 0 < len(picked) == len(allowed)  # every allowed patch, in some order
    assert (
        torch.cdist(picked, allowed, compute_mode="donot_use_mm_for_euclid_dist").min(1).values.max() < 1e-6
    )
    assert len(features_matching(data, model, exclude, words, margin=0.0, count=2)) == 2
    with pytest.raises(ValueError, match="no patch matching"):
        features_matching(data, model, torch.ones(12, 2, 3, dtype=torch.bool), words)
    with pytest.raises(ValueError, match="obstacle swap words: \\['asphalt'\\] are not class words"):
        features_matching(data, model, exclude, ["asphalt"])


def test_obstacle_swap_trains_on_roadside_appearances_of_fm_features_only(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("DA_ENGINE_CACHE_DIR", str(tmp_path / "work"))
    small = [*TINY_TRAINING, "--out", str(tmp_path / "ckpt")]
    train_main(["--method", "ours", "--model", "random:clip-tiny", "--obstacle-swap", "0.5", *small])
    manifest = json.loads((tmp_path / "ckpt" / "manifest.json").read_text())
    assert manifest["train_config"]["obstacle_swap_prob"] == 0.5
    assert manifest["data"]["collect"]["record_obstacles"]  # the swap needs to know where obstacles are
    assert manifest["obstacle_swap_words"] == list(ROADSIDE_WORDS)
    with pytest.raises(ValueError, match="--obstacle-swap paints text-aligned features"):
        train_main(["--method", "no_fm", "--obstacle-swap", "0.5", *small])
    with pytest.raises(ValueError, match="--obstacle-swap-with is what --obstacle-swap paints with"):
        train_main(["--method", "ours", "--obstacle-swap-with", "road", *small])
    with pytest.raises(ValueError, match="--obstacle-swap-cover picks what --obstacle-swap paints"):
        train_main(["--method", "ours", "--obstacle-swap-cover", "0.001", *small])
    with pytest.raises(ValueError, match="--obstacle-swap-with: \\['tarmac'\\] are not class words"):
        train_main(["--method", "ours", "--obstacle-swap", "0.5", "--obstacle-swap-with", "tarmac", *small])
