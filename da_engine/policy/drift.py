"""Drift removal: take a scene's drift out of the features a policy reads, along directions named in words.

    python -m da_engine.policy.drift CHECKPOINT --out DIR [--pairs summer:winter day:night ...]
        [--episodes 16] [--data-seed 0] [--threads N]

Out of distribution `mini`'s patch features drift (the city's road: cosine 0.72 to ID road), and the
drift steers a policy trained on ID frames off its lane. Much of it lies along directions language
names: the difference of the text features of "summer" and "winter", "day" and "night", "rural" and
"urban" sits at cosine 0.3-0.6 to the shift of the mean image feature between those conditions (in
384 dimensions, where unrelated directions sit near 0; docs/policy/README.md). This command gives a
trained checkpoint a fixed first step *without training it*: the text differences of ``--pairs``
("in:out", the in-distribution word first), orthonormalised, span the directions, and every row of
the feature grid loses the part of its mean's departure from the ID mean of that row (expert-driven ID
frames of training seeds, as the gate's background tokens) that lies in their span. An ID frame has no
departure to lose, and no scenario is told which condition it is in. The gate and the obstacle head's
first pass still read the features as they come (`da_engine.policy.network`).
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
from da_engine.policy.data import FeatureSet
from da_engine.policy.gate import expert_id_features, load_feature_policy, save_derived, source_entry
from da_engine.policy.network import DrivingPolicy
from da_engine.runtime import configure_cpu

# The in-distribution scenario's factors against the others DriveWorld renders (chosen before any run).
DEFAULT_PAIRS: tuple[str, ...] = (
    "summer:winter",
    "summer:autumn",
    "summer:spring",
    "day:night",
    "dry:rain",
    "rural:urban",
)


def drift_directions(model: VisionLanguageModel, pairs: Sequence[str]) -> torch.Tensor:
    """(K, D) orthonormal basis of the span of the text differences ``out - in`` of the "in:out" pairs."""
    words = [pair.split(":") for pair in pairs]
    if not words or any(len(pair) != 2 or "" in pair for pair in words):
        raise ValueError(f"pairs take the form 'in:out', e.g. 'summer:winter'; got {list(pairs)}")
    unique = list(dict.fromkeys(word for pair in words for word in pair))
    embeddings = ConceptBank.from_model(model, unique).embeddings
    index = {word: i for i, word in enumerate(unique)}
    differences = torch.stack([embeddings[index[out]] - embeddings[index[in_]] for in_, out in words])
    basis, triangular = torch.linalg.qr(differences.T.double())
    if triangular.diagonal().abs().min() < 1e-6:
        raise ValueError(f"pairs: the text differences of {list(pairs)} are linearly dependent")
    return basis.T.float()


def add_drift_removal(
    policy: DrivingPolicy, pairs: Sequence[str], model: VisionLanguageModel, data: FeatureSet
) -> DrivingPolicy:
    """``policy`` (its weights unchanged) reading ``data``'s features with the drift along ``pairs``
    removed; each grid row's ID mean is taken over ``data`` (ID frames)."""
    out = DrivingPolicy(replace(policy.config, drift_pairs=tuple(pairs)))
    out.load_state_dict({**out.state_dict(), **policy.state_dict()})
    id_mean = data.features.float().mean((0, 2))  # (H', D)
    out.set_drift(drift_directions(model, pairs), id_mean)
    return out


def drift_checkpoint(
    checkpoint: str, pairs: Sequence[str], episodes: int, data_seed: int
) -> tuple[DrivingPolicy, dict[str, Any]]:
    """The policy of ``checkpoint`` with drift removal and the manifest entries that say how it was made."""
    loaded = load_feature_policy(checkpoint, "drift removal")
    if loaded.policy.config.drift_pairs:
        raise ValueError(f"{checkpoint} already removes drift along {list(loaded.policy.config.drift_pairs)}")
    replace(loaded.policy.config, drift_pairs=tuple(pairs))  # malformed pairs fail before the episodes
    model, data, mean_over = expert_id_features(loaded, episodes, data_seed, "the ID row means")
    policy = add_drift_removal(loaded.policy, pairs, model, data)
    info = {"pairs": list(pairs), "mean_over": mean_over}
    return policy.eval(), {**loaded.manifest, "source": source_entry(loaded.manifest), "drift": info}


def main(argv: Sequence[str] | None = None) -> Path:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m da_engine.policy.drift", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("checkpoint", help="checkpoint directory or shipped policy name")
    parser.add_argument("--out", required=True, help="directory of the new checkpoint")
    parser.add_argument("--pairs", nargs="+", default=list(DEFAULT_PAIRS), metavar="IN:OUT")
    parser.add_argument("--episodes", type=int, default=16, help="ID expert episodes for the row means")
    parser.add_argument("--data-seed", type=int, default=0, help="training-seed block of those episodes")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    configure_cpu(args.threads)
    policy, manifest = drift_checkpoint(args.checkpoint, args.pairs, args.episodes, args.data_seed)
    command = "python -m da_engine.policy.drift " + shlex.join(argv)
    out = save_derived(args.out, policy, manifest, command, "drift removal (untrained)")
    print(json.dumps({"out": str(out), "drift": manifest["drift"]}))
    return out


if __name__ == "__main__":
    main()
