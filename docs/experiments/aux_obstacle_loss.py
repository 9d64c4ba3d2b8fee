"""Experiment behind the README's last two "Policies" rows: an auxiliary per-patch obstacle loss.

    python docs/experiments/aux_obstacle_loss.py AUX_WEIGHT EPISODES EPOCHS   # README: 1.0 96 8, 0.0 96 8

Records EPISODES perturbed expert episodes of the ID scenario with late reactions (p 0.5) and the
expert's catch-up gain (3 rad/s), keeping the label maps; featurizes them with `mini` (masked, stride
16); trains the shared policy head plus a linear "car in this patch" head on its patch tokens (binary
cross-entropy, weight AUX_WEIGHT; 0 is the control) and scores closed-loop soft success on 32 ID
episodes from the validation seed range. A one-off script until the loss is a trainer option.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from da_engine.models import load_model
from da_engine.policy.collect import CollectConfig, StepContext, _noisy_expert
from da_engine.policy.featurizers import build_featurizer
from da_engine.policy.network import DrivingPolicy, PolicyConfig
from da_engine.world.env import DriveWorld
from da_engine.world.expert import ExpertConfig
from da_engine.world.labels import CLASS_ID
from da_engine.world.scenario import ID_SCENARIO

GRID = (6, 10)  # mini's stride-16 patch grid of a 96x160 frame
COLLECT = CollectConfig(late_reaction_prob=0.5, expert_catch_up_freq=3.0)


def world(seeds: list[int], labels: bool) -> DriveWorld:
    return DriveWorld(
        [ID_SCENARIO],
        num_envs=len(seeds),
        start_lateral_m=COLLECT.start_lateral_m if labels else 0.0,
        start_heading_rad=COLLECT.start_heading_rad if labels else 0.0,
        autoreset="disabled",
        render_labels=labels,
        expert=ExpertConfig(catch_up_freq=COLLECT.expert_catch_up_freq),
    )


def record(seeds: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames, car masks and expert labels of noisy-expert episodes, every second control step."""
    frames, masks, actions = [], [], []
    for start in range(0, len(seeds), COLLECT.batch_envs):
        chunk = seeds[start : start + COLLECT.batch_envs]
        env = world(chunk, labels=True)
        drive = _noisy_expert(COLLECT, len(chunk), np.random.default_rng([chunk[0], len(chunk), 7]))
        obs, info = env.reset(seed=chunk)
        active = np.ones(len(chunk), dtype=bool)
        for step in range(env.horizon_steps):
            expert = env.expert_action()
            if step % COLLECT.frame_stride == 0:
                for j in np.flatnonzero(active):
                    frames.append(np.asarray(obs)[j].copy())
                    masks.append(info["labels"][j] == CLASS_ID["car"])
                    actions.append(expert[j].copy())
            context = StepContext(
                np.asarray(obs), expert, np.asarray(info["maneuver"], dtype=str), active, env
            )
            low, high = env.single_action_space.low, env.single_action_space.high
            obs, _, terminated, truncated, info = env.step(np.clip(drive(context), low, high))
            active &= ~(terminated | truncated)
            if not active.any():
                break
    return np.stack(frames), np.stack(masks), np.stack(actions)


class AuxPolicy(DrivingPolicy):
    """The shared head plus a linear obstacle logit per patch token."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__(config)
        self.obstacle = torch.nn.Linear(config.dim, 1)

    def both(self, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.stem(grid)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = self.norm(self.encoder(x + self.pos_embed))
        return self.action_head(x[:, 0]), self.obstacle(x[:, 1:])[..., 0]


def main(aux_weight: float, episodes: int, epochs: int) -> None:
    torch.set_num_threads(2)
    started = time.time()
    train_frames, train_masks, train_actions = record(list(range(1_000_000, 1_000_000 + episodes)))
    val_frames, _, val_actions = record(list(range(2_000_000, 2_000_012)))
    featurizer = build_featurizer("ours", load_model("mini"))

    def featurize(frames: np.ndarray) -> torch.Tensor:
        return torch.cat([featurizer(frames[i : i + 64]).half() for i in range(0, len(frames), 64)])

    x_train, x_val = featurize(train_frames), featurize(val_frames)
    car_cells = F.adaptive_avg_pool2d(torch.from_numpy(train_masks).float()[:, None], GRID)[:, 0] > 0.02
    a_train, a_val = torch.from_numpy(train_actions), torch.from_numpy(val_actions)
    print(f"{len(x_train)} train / {len(x_val)} val frames in {time.time() - started:.0f} s", flush=True)

    policy = AuxPolicy(PolicyConfig(in_dim=x_train.shape[-1], grid=GRID))
    policy.set_action_stats(a_train)
    optimizer = torch.optim.Adam(policy.parameters(), 1e-3, weight_decay=1e-4)
    weights = torch.tensor([1.0, 0.5])  # curvature, speed, as TrainConfig.loss_weights
    generator = torch.Generator().manual_seed(0)

    def action_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ((predicted - policy.normalise(target)).square() * weights).sum(1).mean() / weights.sum()

    for epoch in range(1, epochs + 1):
        policy.train()
        order = torch.randperm(len(x_train), generator=generator)
        for start in range(0, len(x_train), 64):
            index = order[start : start + 64]
            action, logits = policy.both(x_train[index])
            target = car_cells[index].float().flatten(1)
            aux = F.binary_cross_entropy_with_logits(logits, target, pos_weight=torch.tensor(20.0))
            loss = action_loss(action, a_train[index]) + aux_weight * aux
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        policy.eval()
        with torch.no_grad():
            val_loss = float(action_loss(policy.both(x_val)[0], a_val))
        print(json.dumps({"epoch": epoch, "val_loss": round(val_loss, 4)}), flush=True)

    n = 32
    env = world(list(range(2_500_000, 2_500_000 + n)), labels=False)
    obs, _ = env.reset(seed=list(range(2_500_000, 2_500_000 + n)))
    done = np.zeros(n, dtype=bool)
    for _ in range(env.horizon_steps):
        rows = np.flatnonzero(~done)
        actions = np.zeros((n, 2), dtype=np.float32)
        with torch.no_grad():
            actions[rows] = policy(featurizer(np.asarray(obs)[rows])).numpy()
        obs, _, terminated, truncated, _ = env.step(actions)
        done |= terminated | truncated
        if done.all():
            break
    failed_at = env.sim.failed_at
    soft = np.where(failed_at > 0, (failed_at - 1) / env.horizon_steps, 1.0)
    print(
        f"aux weight {aux_weight}: closed-loop soft success {soft.mean():.3f} "
        f"({(failed_at < 0).sum()}/{n} clean)"
    )


if __name__ == "__main__":
    main(float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))
