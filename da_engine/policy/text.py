"""Drive on language: a policy that reads every patch as the text feature of the word it best matches.

    python -m da_engine.policy.text CHECKPOINT --out DIR [--vocabulary scene | WORD ...]

The paper's cross-modal transform at threshold null describes the scene in words alone: each patch
feature becomes the text feature of its best-matching concept. This command builds that transform into
a trained checkpoint *without training it* (`PolicyConfig.text_vocabulary`): the weights stay as they
are, and every part of the policy (stem, background gate, drift removal, the obstacle head's first
pass) reads the text features, so the checkpoint drives exactly as ``CHECKPOINT`` under
``--latent`` with the cross-modal transform at null over the same words, and `closed_loop`, the paper
benches and the service need no transform to drive it that way.

A policy learns to drive on text by training on it: `policy.train --augment` with that transform and
``--augment-prob 1`` (with ``--self-distill``, from the actions of the ``--init`` weights on the image
features; docs/policy/README.md, session 30). Stamping an image-trained policy works too, and drives as
badly as the cross-modal bench says it does.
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

from da_engine.latent import ConceptBank, TextEncoder
from da_engine.policy.gate import load_feature_policy, save_derived, source_entry
from da_engine.policy.network import DrivingPolicy
from da_engine.runtime import configure_cpu
from da_engine.world.labels import SCENE_CONCEPTS


def text_vocabulary(words: Sequence[str]) -> tuple[str, ...]:
    """``scene`` (DriveWorld's class words and "dark") or the words themselves, once each."""
    vocabulary = SCENE_CONCEPTS if list(words) == ["scene"] else tuple(words)
    if not vocabulary or len(set(vocabulary)) != len(vocabulary) or not all(w.strip() for w in vocabulary):
        raise ValueError(f"vocabulary: expected 'scene' or distinct non-empty words, got {list(words)}")
    return vocabulary


def add_text_reading(policy: DrivingPolicy, words: Sequence[str], model: TextEncoder) -> DrivingPolicy:
    """``policy`` (its weights unchanged) reading each patch as its best-matching word's text feature."""
    vocabulary = text_vocabulary(words)
    out = DrivingPolicy(replace(policy.config, text_vocabulary=vocabulary))
    out.load_state_dict({**out.state_dict(), **policy.state_dict()})
    out.set_text_basis(ConceptBank.from_model(model, list(vocabulary)).embeddings)
    return out.eval()


def text_checkpoint(checkpoint: str, words: Sequence[str]) -> tuple[DrivingPolicy, dict[str, Any]]:
    """The policy of ``checkpoint`` reading text, and the manifest entries that say how it was made."""
    loaded = load_feature_policy(checkpoint, "the text reading")
    from da_engine.models import load_model

    policy = add_text_reading(loaded.policy, words, load_model(loaded.manifest["model_id"]))
    info = {"vocabulary": list(policy.config.text_vocabulary)}
    return policy, {**loaded.manifest, "source": source_entry(loaded.manifest), "text": info}


def main(argv: Sequence[str] | None = None) -> Path:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="python -m da_engine.policy.text", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("checkpoint", help="checkpoint directory or shipped policy name")
    parser.add_argument("--out", required=True, help="directory of the new checkpoint")
    parser.add_argument(
        "--vocabulary", nargs="+", default=["scene"], metavar="WORD", help="'scene' or the words to read"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    configure_cpu(args.threads)
    policy, manifest = text_checkpoint(args.checkpoint, args.vocabulary)
    command = "python -m da_engine.policy.text " + shlex.join(argv)
    out = save_derived(args.out, policy, manifest, command, "text reading (untrained)")
    print(json.dumps({"out": str(out), "text": manifest["text"]}))
    return out


if __name__ == "__main__":
    main()
