"""The background gate: put it in front of a policy, for training (``train --gate-background``) or as is.

    python -m da_engine.policy.gate CHECKPOINT --out DIR [--background roadside | WORD ...] [--margin 0.02]
        [--episodes 16] [--data-seed 0] [--threads N]

The gate (see `da_engine.policy.network`) matches each patch feature to DriveWorld's class words and
replaces the tokens of roadside patches by one background token. On its own, this command gives a
trained checkpoint the gate *without training it*: the weights stay as they are and the background
token of each grid position is the mean token the policy's stem makes of roadside patches there in
expert-driven ID frames (the
first ``--episodes`` training seeds of ``--data-seed``; training seeds, never a selection or evaluation
seed). The policy then reads every roadside as the average ID roadside it was trained on. Fine-tuning
a DAgger-trained policy on its behaviour-cloning data alone undoes what DAgger taught it
(docs/policy/README.md), which is why the untrained gate exists.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from da_engine.latent import ConceptBank
from da_engine.models.base import VisionLanguageModel
from da_engine.policy.checkpoint import LoadedPolicy, load_policy, save_checkpoint
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import FeatureSet, featurize_rollouts
from da_engine.policy.network import DrivingPolicy, PolicyConfig, wins_by_margin
from da_engine.policy.seeds import train_seeds
from da_engine.runtime import configure_cpu
from da_engine.version import git_commit
from da_engine.world.labels import CLASS_WORDS

# What grows or stands beside the road (DriveWorld class words): the default background. Sky is not
# among them: the upper part of a car ahead often best-matches "sky", and gating sky cost the shipped
# policy more ID avoidance than the rest (deploy-time test, docs/policy/README.md).
ROADSIDE_WORDS: tuple[str, ...] = (
    "grass",
    "crop field",
    "snow",
    "tree",
    "bush",
    "fence",
    "building",
    "sidewalk",
    "pole",
)
MEAN_SAMPLE = 2048  # frames the background token's mean is taken over


def background_words(words: Sequence[str], field: str = "background") -> tuple[str, ...]:
    """``roadside`` or class words -> the word tuple; anything else is an error naming ``field``."""
    background = ROADSIDE_WORDS if list(words) == ["roadside"] else tuple(words)
    unknown = sorted(set(background) - set(CLASS_WORDS))
    if unknown or not background:
        raise ValueError(
            f"{field}: {unknown} are not class words; accepted: 'roadside' or words of {list(CLASS_WORDS)}"
        )
    return background


def add_background_gate(
    start: PolicyConfig | DrivingPolicy,
    words: Sequence[str],
    margin: float,
    model: VisionLanguageModel,
    data: FeatureSet,
    obstacle_threshold: float | None = None,
) -> DrivingPolicy:
    """``start`` (its weights, when a policy) with the background gate in front of its stem.

    Each position's background token starts as the mean token of ``data``'s background patches there
    (the mean over all positions where none was background), so the policy begins close to how it
    read an average roadside at that place in the frame.
    """
    config = start if isinstance(start, PolicyConfig) else start.config
    gate = {
        "gate_vocabulary": CLASS_WORDS,
        "gate_background": background_words(words),
        "gate_margin": margin,
        "gate_obstacle_threshold": obstacle_threshold,
    }
    policy = DrivingPolicy(replace(config, **gate))
    if isinstance(start, DrivingPolicy):
        policy.load_state_dict({**policy.state_dict(), **start.state_dict()})
    else:
        policy.set_action_stats(data.actions.float())
    policy.set_gate_basis(ConceptBank.from_model(model, CLASS_WORDS).embeddings)
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))
    sample = data.features[order[:MEAN_SAMPLE]]
    with torch.no_grad():
        mask = policy.background_mask(sample)[..., None].float()  # (N, H'*W', 1)
        if not mask.any():
            raise ValueError("no patch of the data matches a background word: no mean for the background")
        tokens = policy.stem(sample)  # (N, H'*W', dim)
        summed, count = (tokens * mask).sum(0), mask.sum(0)  # per position
        # Positions where no sampled patch was background (the road ahead) get the overall mean.
        overall = summed.sum(0) / count.sum()
        per_position = torch.where(count > 0, summed / count.clamp(min=1), overall)
        policy.background_token.copy_(per_position)
    return policy


def features_matching(
    data: FeatureSet,
    model: VisionLanguageModel,
    exclude: torch.Tensor,
    words: Sequence[str] = ROADSIDE_WORDS,
    margin: float = 0.02,
    count: int = 4096,
    seed: int = 0,
) -> torch.Tensor:
    """(<= count, D) patch features of ``data`` whose best class word is one of ``words`` by more than
    ``margin``, outside the ``exclude`` (N, H', W') tokens (those an obstacle touches). Real image
    features of the ID frames, the appearances `TrainConfig.obstacle_swap_prob` paints over obstacles:
    by default what the gate calls roadside, or e.g. ``("road",)`` to paint the obstacle away."""
    words = background_words(words, "obstacle swap words")
    basis = ConceptBank.from_model(model, CLASS_WORDS).embeddings
    is_wanted = torch.tensor([word in words for word in CLASS_WORDS])
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(data), generator=generator)[:MEAN_SAMPLE]
    sample = data.features[order].float()
    picked = wins_by_margin(sample, basis, is_wanted, margin) & ~exclude[order].flatten(1)
    features = sample.flatten(1, 2)[picked]
    if not len(features):
        raise ValueError(
            f"no patch matching {list(words)} outside the excluded tokens: no appearances to draw from"
        )
    return features[torch.randperm(len(features), generator=generator)[:count]]


def gate_checkpoint(
    checkpoint: str,
    words: Sequence[str],
    margin: float,
    episodes: int,
    data_seed: int,
    obstacle_threshold: float | None = None,
) -> tuple[DrivingPolicy, dict[str, Any]]:
    """The gated policy of ``checkpoint`` and the manifest entries that say how it was made."""
    loaded = load_feature_policy(checkpoint, "the gate")
    if loaded.policy.config.gate_vocabulary:
        raise ValueError(f"{checkpoint} already has a background gate")
    model, data, mean_over = expert_id_features(loaded, episodes, data_seed, "the background mean")
    policy = add_background_gate(loaded.policy, words, margin, model, data, obstacle_threshold)
    info = {
        "background": list(policy.config.gate_background),
        "margin": margin,
        "obstacle_threshold": obstacle_threshold,
        "mean_over": mean_over,
    }
    return policy.eval(), {**loaded.manifest, "source": source_entry(loaded.manifest), "gate": info}


def load_feature_policy(checkpoint: str, what: str, *, replaces_text_reading: bool = False) -> LoadedPolicy:
    """A checkpoint that reads raw text-aligned patch features (method ``ours``, linear stem); one that
    reads them as text only where ``what`` replaces that reading instead of wrapping it."""
    loaded = load_policy(checkpoint)
    if loaded.method != "ours" or loaded.policy.config.stem != "linear":
        raise ValueError(
            f"{checkpoint}: {what} reads raw text-aligned patch features (method 'ours', linear stem); "
            f"this checkpoint is {loaded.method!r} with stem {loaded.policy.config.stem!r}"
        )
    # A gate or drift stage reads the image features, so it goes in front of a text reading, not after it.
    if loaded.policy.config.text_vocabulary and not replaces_text_reading:
        raise ValueError(f"{checkpoint} reads text features (da_engine.policy.text): add {what} first")
    return loaded


def expert_id_features(
    loaded: LoadedPolicy, episodes: int, data_seed: int, purpose: str
) -> tuple[VisionLanguageModel, FeatureSet, dict[str, Any]]:
    """The policy's model and its features of ``episodes`` expert-driven ID episodes of training seeds
    (never a selection or evaluation seed), and the manifest entry that says which."""
    if episodes < 1:
        raise ValueError(f"episodes: expected >= 1 expert episodes for {purpose}, got {episodes}")
    from da_engine.models import load_model

    model = load_model(loaded.manifest["model_id"])
    seeds = train_seeds(data_seed, episodes)
    rollouts = collect_expert_rollouts("ID", seeds, CollectConfig(frame_size=loaded.frame_size))
    data = featurize_rollouts(loaded.featurizer(model), rollouts)
    return model, data, {"scenario": "ID", "seeds": [seeds.start, seeds.stop], "frames": len(rollouts)}


def save_derived(out: str, policy: DrivingPolicy, manifest: dict[str, Any], command: str, stage: str) -> Path:
    """Save a checkpoint made from another without training: its source's manifest, less what
    described the training, with this command and stage."""
    dropped = ("created_at", "model_selection", "trained_as", "replaces")
    manifest = {
        **{k: v for k, v in manifest.items() if k not in dropped},
        "command": command,
        "code_version": git_commit() or "unknown",
        "stage": stage,
    }
    return save_checkpoint(out, policy, manifest)


def source_entry(manifest: dict[str, Any]) -> dict[str, Any]:
    """What a checkpoint derived from this one records of it: the chain of commands that rebuilds it."""
    entry = {"sha256": manifest["sha256"], "command": manifest["command"], "init": manifest.get("init")}
    if "source" in manifest:  # a gate, drift or text stage: the weights it wrapped
        entry["source"] = manifest["source"]
    return entry


def main(argv: Sequence[str] | None = None) -> Path:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m da_engine.policy.gate", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("checkpoint", help="checkpoint directory or shipped policy name")
    parser.add_argument("--out", required=True, help="directory of the gated checkpoint")
    parser.add_argument("--background", nargs="+", default=["roadside"], metavar="WORD")
    parser.add_argument("--margin", type=float, default=0.02, help="cosine the background word must win by")
    parser.add_argument(
        "--keep-obstacles",
        type=float,
        default=None,
        metavar="P",
        help="never gate a patch the obstacle head flags above probability P (an ungated pass first)",
    )
    parser.add_argument("--episodes", type=int, default=16, help="ID expert episodes for the background mean")
    parser.add_argument("--data-seed", type=int, default=0, help="training-seed block of those episodes")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    configure_cpu(args.threads)
    policy, manifest = gate_checkpoint(
        args.checkpoint, args.background, args.margin, args.episodes, args.data_seed, args.keep_obstacles
    )
    command = "python -m da_engine.policy.gate " + shlex.join(argv)
    out = save_derived(args.out, policy, manifest, command, "background gate (untrained)")
    print(json.dumps({"out": str(out), "gate": manifest["gate"]}))
    return out


if __name__ == "__main__":
    main()
