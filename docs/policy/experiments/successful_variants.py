"""Learn from the policy's own lucky escapes: self-distillation plus its successful noisy re-drives.

Session 26.

Fine-tunes on the expert's labels lose the shipped `ours`'s swerve (sessions 9-14, 24), while
self-distillation keeps it but can teach nothing new. Between the two lies the policy's own
experience, filtered by outcome (filtered behaviour cloning, the simplest policy improvement):

1. the policy drives ``--seeds`` fresh training episodes (seeds of the BC data seed's block past those
   any shipped recipe used) and the episodes it fails are kept as *hard*;
2. each hard episode is driven again ``--variants`` times with AR(1) noise on the executed curvature
   (std ``--noise`` 1/m, correlation 0.9 per step, about 1 s); the variants that reach the horizon
   are recorded with the executed action as the label;
3. one epoch at lr 3e-4 from the policy on the 96 BC episodes with the policy's own actions as
   targets (the twins' recipe, `--self-distill`) plus those successful variants with the executed
   actions (``--executed-labels all``) or with them in avoidance only and the policy's own clean
   actions elsewhere (``avoidance``), where the noise mostly says where the car already drifted.

The control is the same epoch without step 3's variants, i.e. the twin
`python -m da_engine.policy.train TWIN_ARGS --seed S --out twinS` (`TWIN_ARGS` below), whose data
config, rollouts and feature caches this script reuses.

    python docs/policy/experiments/successful_variants.py ours --out DIR [--seeds 256] [--variants 8]
    python -m da_engine.policy.select DIR twinS --trials 192 --threads 1
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from da_engine.policy.checkpoint import LoadedPolicy, load_policy, save_checkpoint
from da_engine.policy.collect import (
    CollectConfig,
    Driver,
    StepContext,
    collect_batch,
    collect_dataset,
    collect_policy_rollouts,
    drive_world,
)
from da_engine.policy.data import FeatureSet, RolloutSet, featurize_rollouts
from da_engine.policy.featurizers import Featurizer
from da_engine.policy.gate import source_entry
from da_engine.policy.network import DrivingPolicy
from da_engine.policy.seeds import train_seeds
from da_engine.policy.train import build_parser, data_config_of, work_dir
from da_engine.policy.trainer import TrainConfig, predict_normalised, train_policy
from da_engine.runtime import configure_cpu
from da_engine.world.scenario import ID_SCENARIO

# The shipped recipes drew training seeds 0-287 of data seed 0 (96 BC + DAgger rounds of 32-64);
# hard episodes are searched past them.
FIRST_UNUSED_SEED = 400
TWIN_ARGS = (
    "--method ours --fovea 32 40 32 80 --train-episodes 96 --late-reaction-prob 0.5 --catch-up-freq 3 "
    "--obstacle-loss 1 --init ours --self-distill --epochs 1 --lr 3e-4 --threads 1"
)
TWIN = build_parser().parse_args([*shlex.split(TWIN_ARGS), "--out", "twin"])
RECIPE = data_config_of(TWIN)


def full_length(config: CollectConfig) -> int:
    """Frames an episode records when it reaches the horizon; a shorter one ended in a failure (one that
    fails within the last frame stride counts as a success)."""
    return round(config.horizon_s * config.control_hz) // config.frame_stride


def hard_episodes(
    loaded: LoadedPolicy, featurizer: Featurizer, seeds: range, config: CollectConfig
) -> list[tuple[int, int]]:
    """(seed, batch position) of the episodes the policy fails when it drives alone."""
    full = full_length(config)
    driven = collect_policy_rollouts(loaded.policy, featurizer, ID_SCENARIO, seeds, config, expert_prob=0.0)
    hard = []
    for index, seed in enumerate(seeds):
        if int((driven.episodes == seed).sum()) < full:
            hard.append((seed, index % config.batch_envs))
    return hard


def noisy_policy(
    loaded: LoadedPolicy, featurizer: Featurizer, n: int, noise: float, rng: np.random.Generator
) -> Driver:
    """The policy's actions plus AR(1) curvature noise (std ``noise``, correlation 0.9 per step)."""
    state = rng.normal(size=n) * noise
    innovation = noise * np.sqrt(1 - 0.9**2)

    @torch.inference_mode()
    def drive(step: StepContext) -> np.ndarray:
        nonlocal state
        action = loaded.policy(featurizer(step.frames)).float().numpy()
        action[:, 0] += state
        state = 0.9 * state + rng.normal(size=n) * innovation
        return action

    return drive


def successful_variants(
    loaded: LoadedPolicy,
    featurizer: Featurizer,
    hard: list[tuple[int, int]],
    variants: int,
    noise: float,
    config: CollectConfig,
) -> tuple[RolloutSet, dict[str, int]]:
    """Re-drive every hard episode ``variants`` times with noise; keep the re-drives that succeed.

    A DriveWorld batch replays each (seed, position) at most once, so each re-drive round runs the
    hard episodes in groups of distinct batch positions.
    """
    full = full_length(config)
    groups: list[list[tuple[int, int]]] = []
    for episode in hard:
        group = next((g for g in groups if all(p != episode[1] for _, p in g)), None)
        if group is None:
            groups.append(group := [])
        group.append(episode)
    kept, wins = [], {f"{seed}@{position}": 0 for seed, position in hard}
    for variant in range(variants):
        for group in groups:
            seeds, positions = [s for s, _ in group], [p for _, p in group]
            rng = np.random.default_rng([variant, *seeds, 26])
            env = drive_world(ID_SCENARIO, len(group), config)
            driver = noisy_policy(loaded, featurizer, len(group), noise, rng)
            episodes = collect_batch(env, seeds, config, driver, env_index=positions, label_executed=True)
            env.close()
            for (seed, position), episode in zip(group, episodes, strict=True):
                if len(episode) == full:
                    kept.append(episode)
                    wins[f"{seed}@{position}"] += 1
        print(f"  re-drive {variant + 1}/{variants}: {len(kept)} successful so far", flush=True)
    if not kept:
        raise SystemExit(f"no re-drive of the {len(hard)} hard episodes succeeded: nothing to learn from")
    return RolloutSet.concatenate(kept), wins


def own_targets(policy: DrivingPolicy, data: FeatureSet) -> FeatureSet:
    """The data with the policy's own actions as labels (what `--self-distill` trains towards)."""
    own = predict_normalised(policy, data) * policy.action_std + policy.action_mean
    return replace(data, actions=own.float())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="shipped policy name or checkpoint directory (the --init)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--seeds", type=int, default=256, help="fresh training episodes to search")
    parser.add_argument("--variants", type=int, default=8, help="noisy re-drives per hard episode")
    parser.add_argument("--noise", type=float, default=0.01, help="curvature noise std (1/m)")
    parser.add_argument(
        "--executed-labels",
        choices=["all", "avoidance"],
        default="all",
        help="re-drive frames labelled with the executed action: all, or avoidance only (own ones elsewhere)",
    )
    parser.add_argument(
        "--first-seed", type=int, default=FIRST_UNUSED_SEED, help="index of the first searched seed"
    )
    parser.add_argument("--collect-only", action="store_true", help="stop after saving the re-drives")
    parser.add_argument(
        "--also", nargs="*", type=Path, default=[], help="other runs' re-drives to train on too"
    )
    parser.add_argument("--seed", type=int, default=0, help="training shuffle seed (the twin's S)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    configure_cpu(args.threads)
    loaded = load_policy(args.policy)
    featurizer = loaded.featurizer()
    config = RECIPE.collect_config()
    started = time.perf_counter()
    variants_file = args.out.parent / f"{args.out.name}-variants.npz"
    if variants_file.exists():
        variants = RolloutSet.load(variants_file)
        report = json.loads(variants_file.with_suffix(".json").read_text())
    else:
        seeds = train_seeds(RECIPE.data_seed, args.first_seed + args.seeds)[args.first_seed :]
        hard = hard_episodes(loaded, featurizer, seeds, replace(config, record_obstacles=False))
        elapsed = time.perf_counter() - started
        print(f"{len(hard)} of {len(seeds)} episodes failed ({elapsed:.0f} s)", flush=True)
        variants, per_seed = successful_variants(loaded, featurizer, hard, args.variants, args.noise, config)
        report = {
            "searched": [seeds.start, seeds.stop],
            "successful_redrives": per_seed,
            "frames": len(variants),
        }
        variants_file.parent.mkdir(parents=True, exist_ok=True)
        variants.save(variants_file)
        variants_file.with_suffix(".json").write_text(json.dumps(report, indent=1))
    collect_s = time.perf_counter() - started
    if args.collect_only:
        return
    variants = RolloutSet.concatenate([variants, *(RolloutSet.load(path) for path in args.also)])
    cache = work_dir() / "features"
    train_rollouts, val_rollouts, data_info = collect_dataset(RECIPE, work_dir() / "rollouts")
    bc = own_targets(loaded.policy, featurize_rollouts(featurizer, train_rollouts, cache))
    redrives = featurize_rollouts(featurizer, variants, cache)
    if args.executed_labels == "avoidance":
        # Elsewhere the executed noise is mostly what put the car where it is: as a label it would
        # teach to steer further the way the car already drifts.
        avoiding = torch.from_numpy(redrives.maneuvers == "avoidance")[:, None]
        own = own_targets(loaded.policy, redrives).actions
        redrives = replace(redrives, actions=torch.where(avoiding, redrives.actions, own))
    train = FeatureSet.concatenate([bc, redrives])
    val = featurize_rollouts(featurizer, val_rollouts, cache)
    print(f"training on {len(bc)} self-distilled + {len(train) - len(bc)} variant frames", flush=True)
    result = train_policy(
        loaded.policy,
        train,
        val,
        TrainConfig(epochs=TWIN.epochs, lr=TWIN.lr, seed=args.seed, obstacle_loss_weight=TWIN.obstacle_loss),
        log=lambda m: print(json.dumps({k: round(v, 5) for k, v in m.items()}), flush=True),
    )
    manifest = {
        **{k: loaded.manifest[k] for k in ("method", "model_id", "featurizer", "frame_size", "text_aligned")},
        "command": "python docs/policy/experiments/successful_variants.py " + shlex.join(sys.argv[1:]),
        "stage": "self-distillation + successful noisy variants",
        "init": source_entry(loaded.manifest),  # the chain that rebuilds it
        "variants": {**report, "also": [str(path) for path in args.also]},
        "data": {**data_info, "train_samples": len(train), "val_samples": len(val)},
        "metrics": {**result.metrics, "collect_s": round(collect_s, 1)},
    }
    save_checkpoint(args.out, result.policy, manifest)
    print(f"wrote {args.out} ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
