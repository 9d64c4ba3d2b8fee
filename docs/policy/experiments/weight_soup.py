"""Average the weights of fine-tunes of one policy: a "model soup" (session 24).

    python docs/policy/experiments/weight_soup.py CKPT CKPT [CKPT ...] --out DIR

One epoch of self-distillation moves out-of-distribution driving by up to 0.07 between training seeds
(session 23's twins), and the shipped policy's ID failures are a few late swerves. Fine-tunes that
start from the same weights stay in one basin, so their mean is a policy too; averaging cancels what
each seed's epoch did at random and keeps what they share. Every checkpoint must have the shipped
checkpoint's architecture and buffers (gate and drift bases, action statistics): those are copied
from the first, and the floating-point parameters averaged. The manifest names every ingredient.
Compare in closed loop with ``python -m da_engine.policy.select DIR --trials N [--scenario S]``.
"""

from __future__ import annotations

import argparse

import torch

from da_engine.policy.checkpoint import load_policy, save_checkpoint
from da_engine.policy.gate import source_entry
from da_engine.version import git_commit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "checkpoints", nargs="+", help="fine-tunes of one policy (the first gives the buffers)"
    )
    parser.add_argument("--out", required=True, help="checkpoint directory to write")
    args = parser.parse_args()
    if len(args.checkpoints) < 2:
        raise SystemExit("a soup needs at least two checkpoints")
    loaded = [load_policy(path) for path in args.checkpoints]
    base = loaded[0]
    configs = {str(item.policy.config.to_dict()) for item in loaded}
    if len(configs) != 1:
        raise SystemExit(
            "the checkpoints differ in their PolicyConfig: only fine-tunes of one policy average"
        )
    # Gate and drift bases and action statistics are not averaged: a soup of policies that read their
    # input differently would be no policy at all.
    for path, item in zip(args.checkpoints[1:], loaded[1:], strict=True):
        differ = [
            name
            for name, buffer in base.policy.named_buffers()
            if not torch.equal(buffer, item.policy.get_buffer(name))
        ]
        if differ:
            raise SystemExit(f"{path}: its buffers {differ} differ from {args.checkpoints[0]}'s")
    parameters = dict(base.policy.named_parameters())
    with torch.no_grad():
        for name, parameter in parameters.items():
            parameter.copy_(torch.stack([item.policy.get_parameter(name) for item in loaded]).mean(0))
    manifest = {
        # How to load and featurize comes from the first; its scores and learning curve are not the soup's.
        **{
            key: value
            for key, value in base.manifest.items()
            if key not in ("created_at", "metrics", "history")
        },
        "command": "python docs/policy/experiments/weight_soup.py "
        + " ".join(args.checkpoints)
        + f" --out {args.out}",
        "code_version": git_commit() or "unknown",
        "stage": f"weight soup of {len(loaded)}",
        # Each ingredient's chain of commands back to its first training run (`gate.source_entry`).
        "soup_of": [
            {"path": path, **source_entry(item.manifest)}
            for path, item in zip(args.checkpoints, loaded, strict=True)
        ],
    }
    save_checkpoint(args.out, base.policy, manifest)
    print(f"wrote {args.out} (mean of {len(loaded)} checkpoints' parameters)")


if __name__ == "__main__":
    main()
