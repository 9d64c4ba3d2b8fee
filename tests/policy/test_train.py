"""Behaviour cloning on tiny synthetic feature sets (learnable maps, so a broken loop cannot pass)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from da_engine.policy.data import FeatureSet
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.policy.trainer import (
    TrainConfig,
    obstacle_targets,
    policy_config_for,
    recently_passed,
    train_policy,
)

SMALL = {"dim": 32, "depth": 1, "heads": 2, "dropout": 0.0}


def _linear_task(n: int, seed: int, text_aligned: bool = True) -> FeatureSet:
    """Curvature and speed are simple functions of the grid: a policy that learns anything gets them."""
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(n, 2, 3, 8, generator=gen)
    curvature = 0.05 * torch.tanh(features[..., 0].mean((1, 2)) * 2)
    speed = 10.0 + 2.0 * features[..., 1].mean((1, 2))
    return FeatureSet(
        features.half(),
        torch.stack([curvature, speed], 1),
        np.full(n, "lane_stable"),
        np.full(n, "rural-summer-dry-day-car"),
        np.arange(n) + seed * n,
        text_aligned,
        {"kind": "synthetic"},
        (8, 12),
    )


def test_learns_the_expert_map_far_better_than_the_mean() -> None:
    train, val = _linear_task(384, 0), _linear_task(128, 1)
    result = train_policy(policy_config_for("ours", train, **SMALL), train, val, TrainConfig(epochs=12))
    baseline = (val.actions - train.actions.mean(0)).abs().mean(0)
    assert result.metrics["val_curvature_mae"] < 0.6 * float(baseline[0])
    assert result.metrics["val_speed_mae"] < 0.6 * float(baseline[1])
    assert not result.policy.training


def test_keeps_the_best_validation_epoch_and_stops_early() -> None:
    train = _linear_task(128, 0)
    noise = _linear_task(64, 1)
    noise.actions = noise.actions[torch.randperm(64, generator=torch.Generator().manual_seed(0))]
    config = TrainConfig(epochs=40, early_stop_patience=2, lr=3e-3)
    result = train_policy(policy_config_for("ours", train, **SMALL), train, noise, config)
    losses = [h["val_loss"] for h in result.history]
    assert result.metrics["val_loss"] == min(losses) == losses[result.best_epoch - 1]
    assert len(losses) - result.best_epoch == 2 < 40 - result.best_epoch


def test_latent_augmentation_edits_a_fraction_of_training_samples_only() -> None:
    train, val = _linear_task(200, 0), _linear_task(40, 1)
    edited: list[int] = []

    def augment(features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        assert isinstance(generator, torch.Generator)
        edited.append(len(features))
        return torch.zeros_like(features)

    config = TrainConfig(epochs=2, augment_prob=0.25)
    train_policy(policy_config_for("ours", train, **SMALL), train, val, config, augment=augment)
    assert 0.15 * 400 < sum(edited) < 0.35 * 400  # two epochs over 200 samples, none of val


def test_augmentation_needs_text_aligned_features() -> None:
    train = _linear_task(16, 0, text_aligned=False)
    with pytest.raises(ValueError, match="text-aligned"):
        train_policy(policy_config_for("ivit", train, **SMALL), train, train, augment=lambda f, generator: f)


def test_pixel_cnn_baseline_learns_from_frames() -> None:
    """no_fm: curvature follows which half of the frame is bright; the CNN stem must pick that up."""
    gen = torch.Generator().manual_seed(0)

    def frames(n: int) -> FeatureSet:
        side = torch.randint(0, 2, (n,), generator=gen)
        pixels = torch.randint(0, 60, (n, 16, 24, 3), generator=gen, dtype=torch.uint8)
        for i, s in enumerate(side.tolist()):
            pixels[i, :, 12 * s : 12 * s + 12] += 180
        actions = torch.stack([0.04 * (side.float() * 2 - 1), torch.full((n,), 9.0)], 1)
        return FeatureSet(
            pixels,
            actions,
            np.full(n, "lane_stable"),
            np.full(n, "x"),
            np.arange(n),
            False,
            {"kind": "pixels"},
            (16, 24),
        )

    train, val = frames(256), frames(64)
    config = policy_config_for("no_fm", train, cnn_channels=(8, 16, 16), **SMALL)
    assert config.stem == "cnn"
    result = train_policy(config, train, val, TrainConfig(epochs=4, batch_size=16))
    assert result.metrics["val_curvature_mae"] < 0.01  # predicting the mean would score 0.04


def test_maneuver_weights_pull_the_fit_towards_weighted_samples() -> None:
    """Half the samples are avoidance with curvature 0.05, half lane_stable with 0, and the features
    cannot tell them apart: the best constant answer is the weighted mean of the two labels."""

    def conflicting(n: int, seed: int) -> FeatureSet:
        data = _linear_task(n, seed)
        data.features = torch.zeros_like(data.features)
        avoid = np.arange(n) % 2 == 1
        data.maneuvers = np.where(avoid, "avoidance", "lane_stable")
        data.actions[:, 0] = torch.from_numpy(np.where(avoid, 0.05, 0.0)).float()
        return data

    train, val = conflicting(256, 0), conflicting(64, 1)
    predicted = {}
    for weights in ((1.0, 1.0, 1.0), (1.0, 9.0, 1.0)):
        config = TrainConfig(epochs=15, lr=3e-3, maneuver_weights=weights)
        result = train_policy(policy_config_for("ours", train, **SMALL), train, val, config)
        with torch.no_grad():
            predicted[weights[1]] = float(result.policy(val.features[:1])[0, 0])
        assert result.metrics["val_avoidance_curvature_mae"] >= 0
        assert "val_recovery_curvature_mae" not in result.metrics  # no recovery samples in val
    assert abs(predicted[1.0] - 0.025) < 0.008  # unweighted: the plain mean
    assert abs(predicted[9.0] - 0.045) < 0.008  # (1 * 0 + 9 * 0.05) / 10


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"epochs": 0}, "epochs"),
        ({"lr": 0.0}, "lr"),
        ({"augment_prob": 1.5}, "augment_prob"),
        ({"obstacle_swap_prob": -0.1}, "obstacle_swap_prob"),
        ({"maneuver_weights": (1.0, 0.0, 1.0)}, "maneuver_weights"),
        ({"maneuver_weights": (1.0, 2.0)}, "maneuver_weights"),
        ({"obstacle_loss_weight": -1.0}, "obstacle_loss_weight"),
        ({"obstacle_threshold": 0.0}, "obstacle_threshold"),
        ({"weight_decay": -1e-4}, "weight_decay"),
        ({"obstacle_swap_cover": 0.0}, "obstacle_swap_cover"),
        ({"channel_lr_scale": 0.0}, "channel_lr_scale"),
    ],
)
def test_bad_train_config_raises(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kwargs)


def test_train_only_moves_the_named_parameters_and_leaves_the_rest_bit_identical() -> None:
    train, val = _linear_task(128, 0), _linear_task(32, 1)
    start = train_policy(policy_config_for("ours", train, **SMALL), train, val, TrainConfig(epochs=1)).policy
    before = {name: p.detach().clone() for name, p in start.named_parameters()}
    config = TrainConfig(epochs=2, lr=3e-3, trainable=("action_head",))
    tuned = train_policy(start, train, val, config).policy
    moved = {name for name, p in tuned.named_parameters() if not torch.equal(p, before[name])}
    assert moved == {name for name in before if name.startswith("action_head.")}
    # Frozen only while it trains: the returned policy is an ordinary trainable module again.
    assert all(p.requires_grad for p in tuned.parameters())
    with pytest.raises(ValueError, match=r"no parameter is named \['head'\].*action_head"):
        train_policy(start, train, val, TrainConfig(epochs=1, trainable=("head",)))


def test_self_distillation_learns_the_start_policys_actions_not_the_labels() -> None:
    train, val = _linear_task(256, 0), _linear_task(64, 1)
    start = train_policy(policy_config_for("ours", train, **SMALL), train, val, TrainConfig(epochs=6)).policy
    scrambled = _linear_task(256, 0)
    scrambled.actions = scrambled.actions[torch.randperm(256, generator=torch.Generator().manual_seed(0))]
    # No weight decay: where the distillation gradient is about 0, Adam turns the decay term alone into
    # full-size steps.
    config = TrainConfig(epochs=3, lr=1e-3, weight_decay=0.0)
    on_labels = train_policy(start, scrambled, val, config).policy
    distilled = train_policy(start, scrambled, val, replace(config, self_distill=True)).policy
    with torch.no_grad():
        reference = start.forward_normalised(val.features)

        def drift(policy: DrivingPolicy) -> float:
            return float((policy.forward_normalised(val.features) - reference).abs().mean())

    # The scrambled labels pull a plain fine-tune away; the distilled copy keeps the start's actions.
    assert drift(distilled) < 0.3 * drift(on_labels)
    with pytest.raises(ValueError, match="self_distill"):
        fresh = policy_config_for("ours", train, **SMALL)
        train_policy(fresh, train, val, replace(config, self_distill=True))


def test_a_teacher_replaces_the_start_policy_as_the_source_of_the_targets() -> None:
    train, val = _linear_task(256, 0), _linear_task(64, 1)
    start = train_policy(policy_config_for("ours", train, **SMALL), train, val, TrainConfig(epochs=6)).policy

    def opposite(task: FeatureSet) -> FeatureSet:
        # Another driver: the opposite curvature, and faster (other output scaling once trained on it).
        task.actions[:, 0] *= -1
        task.actions[:, 1] += 5.0
        return task

    teacher_task, teacher_val = opposite(_linear_task(256, 0)), opposite(_linear_task(64, 1))
    teacher = train_policy(
        policy_config_for("ours", teacher_task, **SMALL), teacher_task, teacher_val, TrainConfig(epochs=6)
    ).policy
    assert not torch.allclose(teacher.action_mean, start.action_mean)
    # The labels are the start's driver, the teacher's validation labels pick the epoch kept.
    config = TrainConfig(epochs=8, lr=3e-3, weight_decay=0.0, self_distill=True)
    taught = train_policy(start, train, teacher_val, config, teacher=teacher).policy
    own = train_policy(start, train, teacher_val, config).policy
    with torch.no_grad():
        wanted = teacher(train.features)
        gap = {
            name: (p(train.features) - wanted).abs().mean(0)
            for name, p in [("start", start), ("taught", taught), ("own", own)]
        }
    # The student moves most of the way to the teacher's physical actions (measured: 0.54 of the gap
    # in curvature left, 0.11 in speed), its own output scaling kept; without the teacher it stays
    # near its start (0.88, 0.95).
    assert torch.equal(taught.action_mean, start.action_mean)
    assert (gap["taught"] < 0.65 * gap["start"]).all()
    assert (gap["own"] > 0.8 * gap["start"]).all()
    with pytest.raises(ValueError, match="teacher.*self_distill=True"):
        train_policy(start, train, val, replace(config, self_distill=False), teacher=teacher)


def test_expert_maneuvers_keep_the_labels_of_those_samples_and_distil_the_rest() -> None:
    train, val = _linear_task(256, 0), _linear_task(64, 1)
    start = train_policy(policy_config_for("ours", train, **SMALL), train, val, TrainConfig(epochs=6)).policy

    def with_avoidance(task: FeatureSet) -> FeatureSet:
        # Every other sample becomes "avoidance": marked in its features and labelled with the opposite
        # curvature, which the start policy never learned.
        avoid = torch.arange(len(task)) % 2 == 0
        task.maneuvers = np.where(avoid.numpy(), "avoidance", "lane_stable")
        marked = task.features.float()
        marked[avoid, ..., 2] += 3.0
        task.features = marked.half()
        task.actions[avoid, 0] *= -1
        return task

    changed, changed_val = with_avoidance(_linear_task(256, 0)), with_avoidance(_linear_task(64, 1))
    avoid = changed.maneuvers == "avoidance"
    config = TrainConfig(epochs=8, lr=3e-3, weight_decay=0.0, self_distill=True)
    distilled = train_policy(start, changed, changed_val, config).policy
    mixed = train_policy(start, changed, changed_val, replace(config, expert_maneuvers=("avoidance",))).policy
    with torch.no_grad():
        reference = start.forward_normalised(changed.features)
        labels = start.normalise(changed.actions.float())

        def error(policy: DrivingPolicy, rows: np.ndarray, target: torch.Tensor) -> float:
            out = policy.forward_normalised(changed.features)
            return float((out[torch.from_numpy(rows), 0] - target[torch.from_numpy(rows), 0]).abs().mean())

    # Avoidance samples follow the expert's labels; lane samples stay near the start policy's actions.
    assert error(mixed, avoid, labels) < 0.5 * error(distilled, avoid, labels)
    assert error(mixed, ~avoid, reference) < 0.5 * error(mixed, avoid, reference)
    with pytest.raises(ValueError, match="expert_maneuvers.*swerve"):
        TrainConfig(self_distill=True, expert_maneuvers=("swerve",))
    with pytest.raises(ValueError, match="expert_maneuvers.*self_distill=False"):
        TrainConfig(expert_maneuvers=("avoidance",))


def test_recently_passed_marks_what_follows_a_near_obstacle_in_the_same_episode() -> None:
    data = _linear_task(6, 0)
    data.frame_size = (32, 24)  # 8-px cover cells (4, 3): rows 2-3 are the frame's lower half
    data.episodes = np.array([1, 1, 1, 1, 2, 2])
    cover = torch.zeros(6, 4, 3, dtype=torch.uint8)
    cover[0, 0, 1] = 255  # far (upper half): not a pass
    cover[1, 3, 0] = 255  # near
    cover[4, 2, 2] = 9
    data.obstacle_cover = cover
    # 4 control steps at 2 a sample: the sample itself and the two before it, inside its episode.
    passed = recently_passed(data, steps=4, steps_per_sample=2)
    assert passed.tolist() == [False, True, True, True, True, True]
    assert recently_passed(data, steps=2, steps_per_sample=2).tolist() == [
        False,
        True,
        True,
        False,
        True,
        True,
    ]
    data.obstacle_cover = None
    with pytest.raises(ValueError, match="obstacle_cover"):
        recently_passed(data, steps=4, steps_per_sample=2)


def test_expert_skips_passes_keeps_the_start_policys_actions_after_a_near_obstacle() -> None:
    train, val = _linear_task(256, 0), _linear_task(64, 1)
    start = train_policy(policy_config_for("ours", train, **SMALL), train, val, TrainConfig(epochs=6)).policy

    def recovering(task: FeatureSet) -> FeatureSet:
        # Every sample recovers, labelled with the opposite curvature of what the start policy learned.
        # Episodes of two samples; every other episode's first frame shows a near obstacle (cover in the
        # lower half), and its samples are marked in their features (as a memory would tell them).
        n = len(task)
        task.maneuvers = np.full(n, "recovery")
        task.actions[:, 0] *= -1
        task.episodes = np.repeat(np.arange(n // 2), 2)
        task.frame_size = (16, 24)
        task.obstacle_cover = torch.zeros(n, 2, 3, dtype=torch.uint8)
        task.obstacle_cover[0::4, 1, 1] = 255
        marked = task.features.float()
        marked[(torch.arange(n) // 2) % 2 == 0, ..., 2] += 3.0
        task.features = marked.half()
        return task

    changed = recovering(_linear_task(256, 0))
    after = recently_passed(changed, steps=2, steps_per_sample=2)
    assert after.tolist() == [(i // 2) % 2 == 0 for i in range(256)]
    config = TrainConfig(
        epochs=8,
        lr=3e-3,
        weight_decay=0.0,
        self_distill=True,
        expert_maneuvers=("recovery",),
        expert_skips_passes_steps=2,
    )
    policy = train_policy(start, changed, recovering(_linear_task(64, 1)), config).policy
    with torch.no_grad():
        out = policy.forward_normalised(changed.features)[:, 0]
        reference = start.forward_normalised(changed.features)[:, 0]
        labels = start.normalise(changed.actions.float())[:, 0]

    def error(rows: torch.Tensor, target: torch.Tensor) -> float:
        return float((out[rows] - target[rows]).abs().mean())

    # After a pass the start policy's actions stay; elsewhere the expert's recovery labels are learned.
    assert error(after, reference) < 0.5 * error(after, labels)
    assert error(~after, labels) < 0.5 * error(~after, reference)
    with pytest.raises(ValueError, match="expert_skips_passes_steps"):
        TrainConfig(self_distill=True, expert_skips_passes_steps=5)


def test_empty_data_is_refused() -> None:
    empty = _linear_task(4, 0).subset(np.array([], dtype=np.int64))
    with pytest.raises(ValueError, match="non-empty"):
        train_policy(PolicyConfig(in_dim=8, grid=(2, 3), **SMALL), empty, empty)


def _obstacle_task(n: int, seed: int) -> FeatureSet:
    """A token is an obstacle where feature 2 is its largest (1 token in 8; unchanged by the stem's
    LayerNorm); the recorded cover marks those cells."""
    data = _linear_task(n, seed)
    obstacle = data.features.float().argmax(-1) == 2
    # frame (16, 24) -> 8-px cover cells (2, 3), one per token of the (2, 3) grid
    data.frame_size = (16, 24)
    data.obstacle_cover = (obstacle * 255).to(torch.uint8)
    return data


def test_obstacle_loss_teaches_the_head_where_obstacles_are() -> None:
    train, val = _obstacle_task(384, 0), _obstacle_task(128, 1)
    config = policy_config_for("ours", train, obstacle_head=True, **SMALL)
    on = TrainConfig(epochs=15, lr=3e-3, obstacle_loss_weight=1.0, obstacle_pos_weight=1.0)
    result = train_policy(config, train, val, on)
    assert result.metrics["val_obstacle_recall"] > 0.7
    assert result.metrics["val_obstacle_precision"] > 0.7  # guessing all tokens would score 0.125
    assert result.metrics["train_obstacle_loss"] > 0
    plain = train_policy(config, train, val, TrainConfig(epochs=1))
    assert "val_obstacle_recall" not in plain.metrics  # off by default


def test_obstacle_loss_needs_cover_a_head_and_a_tiling_grid() -> None:
    with_cover, without = _obstacle_task(16, 0), _linear_task(16, 0)
    on = TrainConfig(epochs=1, obstacle_loss_weight=1.0)
    with pytest.raises(ValueError, match="obstacle_cover"):
        train_policy(policy_config_for("ours", without, obstacle_head=True, **SMALL), without, without, on)
    with pytest.raises(ValueError, match="obstacle head"):
        train_policy(policy_config_for("ours", with_cover, **SMALL), with_cover, with_cover, on)
    with_cover.obstacle_cover = torch.zeros(16, 3, 3, dtype=torch.uint8)  # 3 cover rows, 2 token rows
    with pytest.raises(ValueError, match="tile"):
        config = policy_config_for("ours", with_cover, obstacle_head=True, **SMALL)
        train_policy(config, with_cover, with_cover, on)


def test_augmentation_can_leave_obstacle_tokens_unedited() -> None:
    """With augment_keeps_obstacles the policy is fed edited features everywhere but where an obstacle
    lies: the label (swerve or not) depends on those tokens."""
    train = _obstacle_task(64, 0)
    obstacle = train.obstacle_cover.bool()
    fed: list[torch.Tensor] = []

    class Recording(DrivingPolicy):
        def forward_features(
            self,
            grid: torch.Tensor,
            obstacle_probability: torch.Tensor | None = None,
            memory: torch.Tensor | None = None,
        ) -> torch.Tensor:
            fed.append(grid.detach().clone())
            return super().forward_features(grid, obstacle_probability, memory)

    def erase(features: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.full_like(features, 7.0)

    policy = Recording(policy_config_for("ours", train, **SMALL))
    config = TrainConfig(epochs=1, batch_size=64, augment_prob=1.0, augment_keeps_obstacles=True)
    # One batch holds every sample, in shuffled order: compare tokens by value.
    train_policy(policy, train, train, config, augment=erase)
    grid = fed[0]  # the one training batch (validation batches follow)
    erased = (grid == 7.0).all(-1)
    assert erased.sum() > 0
    original = {tuple(row.flatten().tolist()) for row in train.features.float()[obstacle].unsqueeze(1)}
    assert all(tuple(token.tolist()) in original for token in grid[~erased])
    assert int((~erased).sum()) == int(obstacle.sum())  # exactly the obstacle tokens survive
    with pytest.raises(ValueError, match="obstacle_cover"):
        train_policy(policy, _linear_task(16, 0), _linear_task(16, 0), config, augment=erase)


@pytest.mark.parametrize("cover", [0.02, 1e-9])
def test_obstacle_swap_paints_exactly_the_obstacle_tokens_with_drawn_appearances(cover: float) -> None:
    """obstacle_swap_prob 1: every obstacle token of every training sample becomes one of the given
    appearances (independent draws), every other token stays as recorded, and labels are kept. A token
    an obstacle barely touches (a trace, 1 % of its cell) is painted only when ``cover`` is below that."""
    train = _obstacle_task(64, 0)
    trace = train.features.float().argmax(-1) == 1
    train.obstacle_cover[trace] = 3  # 3/255 of the cell
    obstacle = train.obstacle_cover.bool() if cover < 0.01 else train.obstacle_cover == 255
    appearances = 100.0 + torch.arange(4.0)[:, None].expand(4, 8)  # row i is all 100 + i
    fed: list[torch.Tensor] = []

    class Recording(DrivingPolicy):
        def forward_features(
            self,
            grid: torch.Tensor,
            obstacle_probability: torch.Tensor | None = None,
            memory: torch.Tensor | None = None,
        ) -> torch.Tensor:
            fed.append(grid.detach().float().clone())
            return super().forward_features(grid, obstacle_probability, memory)

    policy = Recording(policy_config_for("ours", train, **SMALL))
    config = TrainConfig(epochs=1, batch_size=64, obstacle_swap_prob=1.0, obstacle_swap_cover=cover)
    train_policy(policy, train, train, config, obstacle_appearances=appearances)
    grid = fed[0]  # the one training batch, shuffled; validation batches follow, unpainted
    painted = (grid >= 100.0).all(-1)
    assert (
        int(painted.sum()) == int(obstacle.sum()) > int((train.obstacle_cover == 255).sum()) * (cover < 0.01)
    )
    assert len(torch.unique(grid[painted][:, 0])) == 4  # independent draws over the appearances
    original = {tuple(token.tolist()) for token in train.features.float()[~obstacle]}
    assert all(tuple(token.tolist()) in original for token in grid[~painted])
    assert torch.equal(fed[1], train.features.float())  # validation sees the recorded features
    with pytest.raises(ValueError, match="obstacle_appearances"):
        train_policy(policy, train, train, config)
    with pytest.raises(ValueError, match="obstacle_cover"):
        train_policy(
            policy, _linear_task(16, 0), _linear_task(16, 0), config, obstacle_appearances=appearances
        )


def test_obstacle_channel_carries_what_painted_over_obstacles_hide() -> None:
    """Every training obstacle is painted over with other tokens' features, so the raw features never
    show one; only the channel (the head's first pass on the unedited features) says they were there.
    With it the policy learns the label that depends on them and keeps it on unpainted validation
    frames; without it it cannot."""

    def obstacle_count_task(n: int, seed: int) -> FeatureSet:
        data = _obstacle_task(n, seed)
        data.actions[:, 0] = 0.05 * data.obstacle_cover.bool().float().sum((1, 2))
        data.actions[:, 1] = 10.0
        return data

    train, val = obstacle_count_task(512, 0), obstacle_count_task(128, 1)
    tokens = train.features.float().flatten(0, 2)
    appearances = tokens[tokens.argmax(-1) != 2][:256]  # real non-obstacle tokens: nothing marks a paint
    config = TrainConfig(
        epochs=15, lr=3e-3, obstacle_loss_weight=1.0, obstacle_pos_weight=1.0, obstacle_swap_prob=1.0
    )
    plain = policy_config_for("ours", train, obstacle_head=True, **SMALL)
    channel = replace(plain, obstacle_channel=True)
    with_channel = train_policy(channel, train, val, config, obstacle_appearances=appearances)
    without = train_policy(plain, train, val, config, obstacle_appearances=appearances)
    assert with_channel.metrics["val_loss"] < 0.7 * without.metrics["val_loss"]
    assert with_channel.metrics["val_obstacle_recall"] > 0.7  # scored on the first pass it reads


def test_channel_lr_scale_speeds_up_the_channel_vector_only() -> None:
    train = _obstacle_task(256, 0)
    config = replace(policy_config_for("ours", train, obstacle_head=True, **SMALL), obstacle_channel=True)
    start = DrivingPolicy(config)  # the vector starts at zero, as when added to a checkpoint
    before = {name: p.detach().clone() for name, p in start.named_parameters()}
    moved = {}
    for scale in (1.0, 30.0):
        run = TrainConfig(epochs=1, lr=1e-3, obstacle_loss_weight=1.0, channel_lr_scale=scale)
        after = {n: p.detach() for n, p in train_policy(start, train, train, run).policy.named_parameters()}
        rest = sum(
            float((after[n] - p).square().sum()) for n, p in before.items() if n != "obstacle_embedding"
        )
        moved[scale] = (float(after["obstacle_embedding"].norm()), rest**0.5)
    assert moved[30.0][0] > 5 * moved[1.0][0] > 0
    assert moved[30.0][1] == pytest.approx(moved[1.0][1], rel=0.5)  # the rest trains at --lr
    with pytest.raises(ValueError, match="channel_lr_scale scales the obstacle channel"):
        train_policy(DrivingPolicy(replace(config, obstacle_channel=False)), train, train, run)


def test_obstacle_targets_of_overlapping_patches_cover_each_patch_window() -> None:
    # 16-px patches every 8 px on a 24x24 frame: a 2x2 token grid over 3x3 cover cells, each token
    # seeing the 2x2 cells of its patch.
    data = _linear_task(2, 0)
    data.features = torch.zeros(2, 2, 2, 8, dtype=torch.float16)
    data.frame_size, data.featurizer = (24, 24), {"kind": "fm", "stride": 8}
    cover = torch.zeros(2, 3, 3, dtype=torch.uint8)
    cover[0, 1, 1] = 255  # the centre cell lies in every patch
    cover[1, 0, 0] = 255  # a corner cell only in the first
    data.obstacle_cover = cover
    policy = DrivingPolicy(policy_config_for("ours", data, obstacle_head=True, **SMALL))
    targets = obstacle_targets(data, policy, threshold=0.25)
    assert targets[0].all()
    assert targets[1].tolist() == [[True, False], [False, False]]
    assert not obstacle_targets(data, policy, threshold=0.3).any()  # each share is 1 cell in 4


def test_obstacle_targets_of_a_fovea_follow_the_zoomed_crop() -> None:
    # A 32x32 frame in 16-px patches (2x2 tokens) plus its centre 16x16 zoomed twice (2x2 more tokens,
    # each showing one 8-px cover cell of the frame).
    data = _linear_task(1, 0)
    data.features = torch.zeros(1, 4, 2, 8, dtype=torch.float16)
    data.frame_size = (32, 32)
    data.featurizer = {"kind": "fm", "fovea": [8, 8, 16, 16], "fovea_zoom": 2}
    cover = torch.zeros(1, 4, 4, dtype=torch.uint8)
    cover[0, 2, 1] = 255  # frame token (1, 0); in the crop, its cell (1, 0)
    data.obstacle_cover = cover
    policy = DrivingPolicy(policy_config_for("ours", data, obstacle_head=True, **SMALL))
    targets = obstacle_targets(data, policy, threshold=0.25)
    assert targets[0].tolist() == [[False, False], [True, False], [False, False], [True, False]]
    data.featurizer = {**data.featurizer, "fovea": [4, 8, 16, 16]}  # off the 8-px cells
    with pytest.raises(ValueError, match="fovea"):
        obstacle_targets(data, policy, threshold=0.25)
