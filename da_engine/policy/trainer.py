"""Behaviour cloning on the privileged expert's labels, over cached features.

`train_policy` is the loop: Adam (paper: 1e-3) with a plateau scheduler on validation loss, early
stopping, the best validation epoch's weights, optional latent augmentation (a `da_engine.latent`
transform applied to a fraction of each batch of cached features), and an optional auxiliary obstacle
loss: binary cross-entropy of the policy's per-token obstacle logit against "an obstacle covers at least
``obstacle_threshold`` of this token's cell" from the recorded label maps. Fine-tunes can freeze all but
some parameters (``trainable``) and learn the starting policy's own actions instead of the expert's
labels (``self_distill``; ``expert_maneuvers`` keeps the labels of some maneuvers). A policy with the
obstacle channel reads its head's first pass on the unedited features, and the obstacle loss trains
that pass. A policy with a memory (``PolicyConfig.memory_steps``) reads, per sample, what it would
remember of its episode's earlier samples, taken from the starting policy's first pass
(`da_engine.policy.memory`). Only the action loss on the expert's labels selects the best epoch. The
command line that records the data and writes checkpoints is `da_engine.policy.train`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from da_engine.policy.data import OBSTACLE_CELL_PX, FeatureSet
from da_engine.policy.featurizers import LatentTransform, apply_latent
from da_engine.policy.memory import dataset_memory, remembered_obstacles
from da_engine.policy.network import ACTION_NAMES, DrivingPolicy, PolicyConfig, token_grid
from da_engine.world.expert import MANEUVERS


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper: Adam 1e-3 with a plateau scheduler)."""

    epochs: int = 40
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    plateau_factor: float = 0.5
    plateau_patience: int = 3
    early_stop_patience: int = 8  # epochs without a better validation loss
    loss_weights: tuple[float, float] = (1.0, 0.5)  # curvature, speed (normalised units)
    # Per-sample weight by the expert's maneuver label (lane_stable, avoidance, recovery), to give a
    # minority maneuver more say. (Upweighting avoidance did not make `ours` swerve: its avoidance
    # labels are +- symmetric along the planned S-curve, so a head that cannot place the obstacle
    # precisely still predicts their mean, about 0; see docs/policy/README.md.)
    maneuver_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    augment_prob: float = 0.5  # fraction of training samples passed through the latent transform
    # Leave every token an obstacle touches unedited (needs obstacle_cover): the expert's swerve label
    # depends on those tokens, and in the ID data they best-match "tree" or "dark" 2.6x as often as
    # other tokens, so an unguarded tree/dark swap erases obstacles and keeps the swerve.
    augment_keeps_obstacles: bool = False
    # Auxiliary obstacle loss (0: off). Needs data recorded with obstacle_cover and a policy with an
    # obstacle head. Obstacle tokens are rare (about 1 in 40), hence the positive-class weight.
    obstacle_loss_weight: float = 0.0
    obstacle_threshold: float = 0.02  # share of a token's cell that makes it an obstacle token
    obstacle_pos_weight: float = 20.0
    # Obstacle-appearance augmentation (0: off): on this fraction of training samples every obstacle
    # token (the obstacle loss's targets) is replaced by a feature drawn from ``obstacle_appearances``
    # (`train_policy`), labels kept: the expert swerves for what is in the lane, whatever it looks
    # like, and the shipped policy does not swerve for a deer its own obstacle head flags. As a
    # fine-tune of that policy it lost to a same-stage control (session 13, docs/policy/README.md).
    obstacle_swap_prob: float = 0.0
    # Share of a token's cell an obstacle must cover for the swap to paint it (the obstacle loss's
    # threshold by default). Lower leaves fewer traces of the obstacle in its neighbours' tokens; the
    # shipped `ours` (session 16) painted every token an obstacle touches (1e-9).
    obstacle_swap_cover: float = 0.02
    # Learning-rate factor of the obstacle channel's vector (PolicyConfig.obstacle_channel): it starts at
    # zero beside tokens of norm ~15 and at the common rate stays near zero (norm 0.04-0.15); at 30x it
    # grew to 1.9 and the policy drove worse out of distribution (session 16, docs/policy/README.md).
    channel_lr_scale: float = 1.0
    # Names (or name prefixes, e.g. "action_head") of the parameters that train; empty: all of them.
    # A fine-tune that should keep what the rest of a checkpoint learned freezes the rest.
    trainable: tuple[str, ...] = ()
    # Self-distillation (needs a policy to start from): the action targets are the starting policy's
    # own actions (or `train_policy`'s teacher's) on the unedited features instead of the expert's
    # labels, so unedited samples pull nothing away from it and edited ones (augment, obstacle swap)
    # teach it to act as it did before the edit. Fine-tuning on the expert's labels lost the shipped
    # policy's ID driving at any step size.
    self_distill: bool = False
    # With self_distill: samples of these maneuvers keep the expert's labels, the rest learn the starting
    # policy's own actions. Meant for DAgger states where the policy swerves too late: the expert's
    # labels pull only where it fails, instead of everywhere, as plain fine-tunes did. Measured once
    # (session 24): a round of it on the shipped `ours` drove ID far worse (0.762 against 0.969 on 192
    # selection episodes): the S-curve's +- labels alone undo the swerve self-distillation taught.
    expert_maneuvers: tuple[str, ...] = ()
    # With expert_maneuvers (> 0): a sample whose frame showed an obstacle in its lower half (a few metres
    # ahead or beside) in the last this many control steps keeps the starting policy's own action, so
    # the expert's recovery labels teach the way back from an off-centre start but not the hold and
    # return of a pass, which one frame cannot tell from it. Reads obstacle_cover (privileged).
    expert_skips_passes_steps: int = 0
    # Control steps between consecutive recorded samples of an episode (CollectConfig.frame_stride):
    # how far back a policy's memory reaches in samples.
    steps_per_sample: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "plateau_patience", "early_stop_patience", "steps_per_sample"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or not 0 < self.plateau_factor <= 1:
            raise ValueError(
                f"lr must be > 0 and plateau_factor in (0, 1], got {self.lr}, {self.plateau_factor}"
            )
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if len(self.maneuver_weights) != len(MANEUVERS) or min(self.maneuver_weights) <= 0:
            raise ValueError(
                f"maneuver_weights must be {len(MANEUVERS)} positive numbers (one per maneuver "
                f"{', '.join(MANEUVERS)}), got {self.maneuver_weights}"
            )
        for name in ("augment_prob", "obstacle_swap_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if not 0 < self.obstacle_swap_cover < 1 or self.channel_lr_scale <= 0:
            raise ValueError(
                "obstacle_swap_cover must be in (0, 1) and channel_lr_scale > 0, got "
                f"{self.obstacle_swap_cover}, {self.channel_lr_scale}"
            )
        unknown = [m for m in self.expert_maneuvers if m not in MANEUVERS]
        if unknown or (self.expert_maneuvers and not self.self_distill):
            raise ValueError(
                f"expert_maneuvers must name maneuvers among {', '.join(MANEUVERS)} and needs self_distill; "
                f"got {list(self.expert_maneuvers)} with self_distill={self.self_distill}"
            )
        if self.expert_skips_passes_steps < 0 or (
            self.expert_skips_passes_steps and not self.expert_maneuvers
        ):
            raise ValueError(
                "expert_skips_passes_steps is a count of control steps >= 0 that narrows expert_maneuvers "
                f"(name at least one); got {self.expert_skips_passes_steps} with "
                f"{list(self.expert_maneuvers)}"
            )
        obstacle = (self.obstacle_loss_weight, self.obstacle_threshold, self.obstacle_pos_weight)
        if obstacle[0] < 0 or not 0 < obstacle[1] < 1 or obstacle[2] <= 0:
            raise ValueError(
                "obstacle_loss_weight must be >= 0, obstacle_threshold in (0, 1) and obstacle_pos_weight "
                f"> 0, got {obstacle}"
            )


@dataclass
class TrainResult:
    policy: DrivingPolicy  # weights of the best validation epoch, eval mode
    history: list[dict[str, float]]
    best_epoch: int
    metrics: dict[str, float]  # of the best epoch: val_loss, val_<action>_mae, train_loss


def _weighted_mse(
    predicted: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, sample_weights: torch.Tensor
) -> torch.Tensor:
    """Loss of normalised actions: per action ``weights``, per sample ``sample_weights``."""
    per_sample = ((predicted - target).square() * weights).sum(1) / weights.sum()
    return (per_sample * sample_weights).sum() / sample_weights.sum()


def _window_share(
    cover: torch.Tensor, frame_size: tuple[int, int], grid: tuple[int, int], stride: int | None
) -> torch.Tensor:
    """(N, 1, cells) cover of a frame -> (N, rows, cols) share of each token's window that is obstacle.

    A token's window is its cell when the tokens tile the frame (``stride`` None), or its patch when a
    dense stride below the patch size makes patches overlap (16-px patches every 8 px: an 11x19 grid
    on a 96x160 frame); either way it must be made of whole 8-px cover cells.
    """
    refusal = ValueError(
        f"the obstacle loss needs each token of a {grid[0]}x{grid[1]} grid to cover whole "
        f"{OBSTACLE_CELL_PX}-px obstacle cells of the {frame_size[0]}x{frame_size[1]} view "
        f"({cover.shape[2]}x{cover.shape[3]} cells); this featurizer's grid does not tile it that way"
    )
    windows, steps = [], []
    for tokens, frame in zip(grid, frame_size, strict=True):
        step = stride if stride is not None else frame // tokens
        window = frame - (tokens - 1) * step
        if step < 1 or window < step or window % OBSTACLE_CELL_PX or step % OBSTACLE_CELL_PX:
            raise refusal
        windows.append(window // OBSTACLE_CELL_PX)
        steps.append(step // OBSTACLE_CELL_PX)
    share = F.avg_pool2d(cover, tuple(windows), tuple(steps))[:, 0]
    if tuple(share.shape[1:]) != grid:
        raise refusal
    return share


def obstacle_targets(data: FeatureSet, policy: DrivingPolicy, threshold: float) -> torch.Tensor:
    """(N, h, w) bool: an obstacle covers at least ``threshold`` of each policy token's window.

    With a fovea the token rows of the zoomed crop follow the frame's; each of them sees the part of
    the crop its patch shows (8 px of the frame for 16-px patches zoomed twice).
    """
    if data.obstacle_cover is None:
        raise ValueError(
            "the obstacle loss needs data recorded with obstacle_cover (DataConfig.record_obstacles, "
            "--obstacle-loss in da_engine.policy.train)"
        )
    grid = token_grid(policy.config)
    cover = data.obstacle_cover[:, None].float() / 255
    stride = data.featurizer.get("stride")
    fovea = data.featurizer.get("fovea")
    if fovea is None:
        return _window_share(cover, data.frame_size, grid, stride) >= threshold
    top, left, height, width = fovea
    zoom = int(data.featurizer.get("fovea_zoom", 2))
    patch = data.frame_size[1] // grid[1]
    frame_rows, crop_rows = data.frame_size[0] // patch, height * zoom // patch
    cell = OBSTACLE_CELL_PX
    if stride is not None or top % cell or left % cell or height % cell or frame_rows + crop_rows != grid[0]:
        raise ValueError(
            f"the obstacle loss with a fovea needs tiling patches (no stride) and a crop on the "
            f"{cell}-px cover cells; got fovea {fovea}, stride {stride}"
        )
    crop = cover[:, :, top // cell : (top + height) // cell, left // cell : (left + width) // cell]
    share = torch.cat(
        [
            _window_share(cover, data.frame_size, (frame_rows, grid[1]), None),
            _window_share(crop, (height, width), (crop_rows, grid[1]), None),
        ],
        dim=1,
    )
    return share >= threshold


def recently_passed(data: FeatureSet, steps: int, steps_per_sample: int) -> torch.Tensor:
    """(N,) bool: the sample's frame, or one of its episode's in the last ``steps`` control steps, shows
    an obstacle in the frame's lower half (from ``obstacle_cover``): the ego is in or just out of a pass."""
    if data.obstacle_cover is None:
        raise ValueError("expert_skips_passes_steps reads where obstacles were: record obstacle_cover")
    rows = data.obstacle_cover.shape[1]
    near = (data.obstacle_cover[:, rows // 2 :].flatten(1).amax(1) > 0).float()[:, None]
    return (near[:, 0] > 0) | (remembered_obstacles(near, data.episodes, steps, steps_per_sample)[:, 0] > 0)


def maneuver_sample_weights(data: FeatureSet, maneuver_weights: tuple[float, ...]) -> torch.Tensor:
    """(N,) weight of each sample from its maneuver label (unknown labels weigh 1)."""
    table = dict(zip(MANEUVERS, maneuver_weights, strict=True))
    return torch.tensor([table.get(m, 1.0) for m in data.maneuvers.tolist()], dtype=torch.float32)


@torch.no_grad()
def evaluate_loss(
    policy: DrivingPolicy,
    data: FeatureSet,
    weights: torch.Tensor,
    maneuver_weights: tuple[float, ...] = (1.0, 1.0, 1.0),
    batch_size: int = 256,
    obstacle_threshold: float | None = None,
    memory: torch.Tensor | None = None,
) -> dict[str, float]:
    """Validation loss (weighted like the training loss), mean absolute error per action (physical
    units), and the curvature error per maneuver (the avoidance one is what closed-loop success needs).
    With ``obstacle_threshold`` also the obstacle head's recall and precision (logit > 0) on the
    obstacle tokens, from the same forward passes. ``memory``: the samples' memory (`dataset_memory`),
    for a policy that has one."""
    policy.eval()
    sample_weights = maneuver_sample_weights(data, maneuver_weights)
    truth = None if obstacle_threshold is None else obstacle_targets(data, policy, obstacle_threshold)
    loss, abs_error, said = 0.0, [], []
    for start in range(0, len(data), batch_size):
        grid, actions = data.features[start : start + batch_size], data.actions[start : start + batch_size]
        chunk = sample_weights[start : start + batch_size]
        # With the obstacle channel the second pass sees the first pass's answer: the first is scored.
        first = policy.first_pass_obstacle_logits(grid) if policy.obstacle_embedding is not None else None
        probability = None if first is None else torch.sigmoid(first.flatten(1))
        remembered = None if memory is None else memory[start : start + batch_size]
        tokens = policy.forward_features(grid, probability, remembered)
        predicted = policy.forward_head(tokens)
        target = policy.normalise(actions)
        loss += float(_weighted_mse(predicted, target, weights, chunk)) * float(chunk.sum())
        abs_error.append((policy.denormalise(predicted) - actions).abs())
        if truth is not None:
            said.append((policy.obstacle_logits(tokens) if first is None else first) > 0)
    errors = torch.cat(abs_error)
    metrics = {"val_loss": loss / float(sample_weights.sum())}
    metrics.update({f"val_{name}_mae": float(errors[:, i].mean()) for i, name in enumerate(ACTION_NAMES)})
    for maneuver in MANEUVERS:
        rows = torch.from_numpy(data.maneuvers == maneuver)
        if rows.any():
            metrics[f"val_{maneuver}_curvature_mae"] = float(errors[rows, 0].mean())
    if truth is not None:
        flagged = torch.cat(said)
        hits = float((flagged & truth).sum())
        metrics["val_obstacle_recall"] = hits / max(float(truth.sum()), 1.0)
        metrics["val_obstacle_precision"] = hits / max(float(flagged.sum()), 1.0)
    return metrics


@torch.no_grad()
def predict_normalised(
    policy: DrivingPolicy, data: FeatureSet, batch_size: int = 256, memory: torch.Tensor | None = None
) -> torch.Tensor:
    """The policy's normalised actions on every sample of ``data`` (eval mode, no dropout); ``memory``
    as `evaluate_loss`'s."""
    was_training = policy.training
    policy.eval()
    out = torch.cat(
        [
            policy.forward_normalised(
                data.features[i : i + batch_size],
                memory=None if memory is None else memory[i : i + batch_size],
            )
            for i in range(0, len(data), batch_size)
        ]
    )
    policy.train(was_training)
    return out


def _is_under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def trainable_parameters(policy: DrivingPolicy, names: tuple[str, ...]) -> list[torch.nn.Parameter]:
    """Mark the parameters ``names`` select (whole names or dotted prefixes; empty: all) as the ones
    that train, freeze the rest, and return the chosen ones."""
    named = dict(policy.named_parameters())
    unknown = [prefix for prefix in names if not any(_is_under(name, prefix) for name in named)]
    if unknown:
        tops = sorted({name.split(".")[0] for name in named})
        raise ValueError(f"trainable: no parameter is named {unknown} or under it; top-level names: {tops}")
    chosen = [p for name, p in named.items() if not names or any(_is_under(name, n) for n in names)]
    policy.requires_grad_(False)
    for parameter in chosen:
        parameter.requires_grad_(True)
    return chosen


def train_policy(
    start: PolicyConfig | DrivingPolicy,
    train: FeatureSet,
    val: FeatureSet,
    config: TrainConfig = TrainConfig(),
    augment: LatentTransform | None = None,
    log: Callable[[dict[str, float]], None] | None = None,
    obstacle_appearances: torch.Tensor | None = None,
    teacher: DrivingPolicy | None = None,
) -> TrainResult:
    """Fit a policy to the expert labels, keeping the best validation epoch.

    ``start``: a config (fresh weights, output scaling fitted to ``train``) or a policy to continue
    from (a copy is trained; its output scaling is kept), as DAgger rounds do.
    ``obstacle_appearances``: (M, D) features that ``config.obstacle_swap_prob`` paints over obstacle
    tokens, each token an independent draw (`da_engine.policy.gate.features_matching`).
    ``teacher``: with ``config.self_distill``, the policy whose actions on the unedited features are the
    targets instead of the starting policy's, e.g. the best-match reader a softmax reader of the same
    weights should drive like (its output scaling may differ: targets are compared in action units).
    """
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"train and val must be non-empty, got {len(train)} and {len(val)} samples")
    if augment is not None and not train.text_aligned:
        raise ValueError("augment needs text-aligned features (ours, mf); this feature set is not")
    if config.augment_keeps_obstacles and (augment is None or train.obstacle_cover is None):
        raise ValueError(
            "augment_keeps_obstacles needs a latent transform (--augment) and data recorded with "
            "obstacle_cover (DataConfig.record_obstacles)"
        )
    if config.obstacle_swap_prob > 0 and (
        obstacle_appearances is None or obstacle_appearances.ndim != 2 or train.obstacle_cover is None
    ):
        raise ValueError(
            "obstacle_swap_prob needs obstacle_appearances, an (M, D) tensor of features, and data recorded "
            "with obstacle_cover (DataConfig.record_obstacles)"
        )
    if config.self_distill and not isinstance(start, DrivingPolicy):
        raise ValueError("self_distill learns from the starting policy's actions: start from a DrivingPolicy")
    if teacher is not None and not config.self_distill:
        raise ValueError("a teacher's actions are the targets of self_distill: set self_distill=True")
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    if isinstance(start, DrivingPolicy):
        policy = copy.deepcopy(start)
    else:
        policy = DrivingPolicy(start)
        policy.set_action_stats(train.actions.float())
    weights = torch.tensor(config.loss_weights, dtype=torch.float32)
    sample_weights = maneuver_sample_weights(train, config.maneuver_weights)
    # What a memory policy remembers, read off the starting weights' first pass and kept fixed.
    train_memory = dataset_memory(policy, train, config.steps_per_sample)
    val_memory = dataset_memory(policy, val, config.steps_per_sample)
    action_targets = policy.normalise(train.actions.float())
    if config.self_distill:
        own = torch.from_numpy(~np.isin(train.maneuvers, config.expert_maneuvers))
        if config.expert_skips_passes_steps:
            own |= recently_passed(train, config.expert_skips_passes_steps, config.steps_per_sample)
        if teacher is None:
            distilled = predict_normalised(policy, train, memory=train_memory)
        else:
            teacher_memory = dataset_memory(teacher, train, config.steps_per_sample)
            taught = predict_normalised(teacher, train, memory=teacher_memory)
            distilled = policy.normalise(teacher.denormalise(taught))
        action_targets = torch.where(own[:, None], distilled, action_targets)
    targets = None
    if config.obstacle_loss_weight > 0:
        targets = obstacle_targets(train, policy, config.obstacle_threshold).flatten(1).float()
        pos_weight = torch.tensor(config.obstacle_pos_weight)
        if policy.obstacle_head is None:
            raise ValueError(
                "obstacle_loss_weight > 0 needs a policy with an obstacle head (PolicyConfig.obstacle_head)"
            )
    # Tokens any obstacle pixel falls in (the smallest positive share counts).
    kept = obstacle_targets(train, policy, 1e-9) if config.augment_keeps_obstacles else None
    swapped = None
    if config.obstacle_swap_prob > 0:
        swapped = obstacle_targets(train, policy, config.obstacle_swap_cover)
        appearances = obstacle_appearances.to(train.features.dtype)
    # The head is scored on validation frames whenever it is trained and they carry the cover.
    scored = config.obstacle_threshold if targets is not None and val.obstacle_cover is not None else None
    if config.channel_lr_scale != 1 and policy.obstacle_embedding is None:
        raise ValueError("channel_lr_scale scales the obstacle channel's rate: the policy has no channel")
    chosen = trainable_parameters(policy, config.trainable)
    channel = [p for p in chosen if p is policy.obstacle_embedding]
    groups = [{"params": [p for p in chosen if p is not policy.obstacle_embedding]}]
    if channel:
        groups.append({"params": channel, "lr": config.lr * config.channel_lr_scale})
    optimizer = torch.optim.Adam(groups, lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimizer, factor=config.plateau_factor, patience=config.plateau_patience
    )
    history: list[dict[str, float]] = []
    best_state, best_epoch, best_loss = copy.deepcopy(policy.state_dict()), 0, math.inf
    for epoch in range(1, config.epochs + 1):
        policy.train()
        order = torch.randperm(len(train), generator=generator)
        total, total_aux = 0.0, 0.0
        for start in range(0, len(train), config.batch_size):
            index = order[start : start + config.batch_size]
            # Stays in the cache dtype (uint8 pixels are scaled by the CNN stem); only edits need floats.
            grid = train.features[index]
            if augment is not None:
                chosen = torch.rand(len(index), generator=generator) < config.augment_prob
                if chosen.any():
                    grid = grid.float()
                    original = grid[chosen]
                    edited = apply_latent(augment, original, True, generator).float()
                    if kept is not None:
                        edited = torch.where(kept[index[chosen]][..., None], original, edited)
                    grid[chosen] = edited
            if swapped is not None:
                # Obstacle tokens of the chosen samples become random appearances (a token-level collage).
                chosen = torch.rand(len(index), generator=generator) < config.obstacle_swap_prob
                mask = swapped[index] & chosen[:, None, None]
                draws = torch.randint(len(appearances), (int(mask.sum()),), generator=generator)
                grid[mask] = appearances[draws].to(grid.dtype)
            probability, first_logits = None, None
            if policy.obstacle_embedding is not None:
                # The channel reads the head on the *unedited* features: a painted-over obstacle is
                # still flagged, so on a painted sample the swerve can only come from the flag. The head
                # is trained on that pass too, the one deployment reads (on the painted pass it would
                # learn to call painted roadside an obstacle).
                first_logits = policy.first_pass_obstacle_logits(train.features[index]).flatten(1)
                probability = torch.sigmoid(first_logits.detach())
            memory = None if train_memory is None else train_memory[index]
            tokens = policy.forward_features(grid, probability, memory)
            target = action_targets[index]
            action_loss = _weighted_mse(policy.forward_head(tokens), target, weights, sample_weights[index])
            loss = action_loss
            if targets is not None:
                logits = policy.obstacle_logits(tokens).flatten(1) if first_logits is None else first_logits
                aux = F.binary_cross_entropy_with_logits(logits, targets[index], pos_weight=pos_weight)
                loss = loss + config.obstacle_loss_weight * aux
                total_aux += float(aux.detach()) * len(index)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(action_loss.detach()) * len(index)
        metrics = {
            "epoch": float(epoch),
            "train_loss": total / len(train),
            "lr": optimizer.param_groups[0]["lr"],
            **evaluate_loss(
                policy, val, weights, config.maneuver_weights, obstacle_threshold=scored, memory=val_memory
            ),
        }
        if targets is not None:
            metrics["train_obstacle_loss"] = total_aux / len(train)
        history.append(metrics)
        if log is not None:
            log(metrics)
        scheduler.step(metrics["val_loss"])
        if metrics["val_loss"] < best_loss:
            best_state, best_epoch, best_loss = copy.deepcopy(policy.state_dict()), epoch, metrics["val_loss"]
        elif epoch - best_epoch >= config.early_stop_patience:
            break
    policy.load_state_dict(best_state)
    policy.requires_grad_(True)  # the returned policy trains as any other when continued
    best = {k: v for k, v in history[best_epoch - 1].items() if k not in ("epoch", "lr")}
    return TrainResult(policy.eval(), history, best_epoch, best)


def policy_config_for(method: str, data: FeatureSet, **overrides: Any) -> PolicyConfig:
    """The head shared by all methods, sized to the feature grid (or pixel frame) of ``data``."""
    stem = "cnn" if method == "no_fm" else "linear"
    return PolicyConfig(in_dim=data.dim, grid=data.grid, stem=stem, **overrides)
