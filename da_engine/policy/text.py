"""Drive on language: a policy that reads every patch as the text feature of a word (its best match).

    python -m da_engine.policy.text CHECKPOINT --out DIR [--vocabulary scene | WORD ...] [--temperature T]

The paper's cross-modal transform at threshold null describes the scene in words alone: each patch
feature becomes the text feature of its best-matching concept. This command builds that transform into
a trained checkpoint *without training it* (`PolicyConfig.text_vocabulary`): the weights stay as they
are, and every part of the policy (stem, background gate, drift removal, the obstacle head's first
pass) reads the text features, so the checkpoint drives exactly as ``CHECKPOINT`` under
``--latent`` with the cross-modal transform at null over the same words, and `closed_loop`, the paper
benches and the service need no transform to drive it that way.

``--temperature T`` (> 0) reads each patch as the mixture of the words' text features weighted by
softmax(similarity / T) instead (`PolicyConfig.text_temperature`): still a description in words, but one
that keeps a near tie. `mini` reads a small obstacle as "road" with "car" a hair behind (session 33), and
the best match alone throws that away. A checkpoint that reads text already gets its reading replaced
(vocabulary and temperature), not a second one on top: that is how session 33 re-read `ours_text`.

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


def add_text_reading(
    policy: DrivingPolicy, words: Sequence[str], model: TextEncoder, temperature: float = 0.0
) -> DrivingPolicy:
    """``policy`` (its weights unchanged) reading each patch as its best-matching word's text feature
    (``temperature`` 0) or their softmax mixture; any reading ``policy`` had is replaced."""
    vocabulary = text_vocabulary(words)
    out = DrivingPolicy(replace(policy.config, text_vocabulary=vocabulary, text_temperature=temperature))
    weights = {name: value for name, value in policy.state_dict().items() if name != "text_basis"}
    out.load_state_dict({**out.state_dict(), **weights})
    out.set_text_basis(ConceptBank.from_model(model, list(vocabulary)).embeddings)
    return out.eval()


def text_checkpoint(
    checkpoint: str, words: Sequence[str], temperature: float = 0.0
) -> tuple[DrivingPolicy, dict[str, Any]]:
    """The policy of ``checkpoint`` reading text, and the manifest entries that say how it was made."""
    loaded = load_feature_policy(checkpoint, "the text reading", replaces_text_reading=True)
    from da_engine.models import load_model

    policy = add_text_reading(loaded.policy, words, load_model(loaded.manifest["model_id"]), temperature)
    info = {"vocabulary": list(policy.config.text_vocabulary), "temperature": temperature}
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
    parser.add_argument(
        "--temperature", type=float, default=0.0, help="softmax scale of the word mixture (0: best match)"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    configure_cpu(args.threads)
    policy, manifest = text_checkpoint(args.checkpoint, args.vocabulary, args.temperature)
    command = "python -m da_engine.policy.text " + shlex.join(argv)
    out = save_derived(args.out, policy, manifest, command, "text reading (untrained)")
    print(json.dumps({"out": str(out), "text": manifest["text"]}))
    return out


if __name__ == "__main__":
    main()
