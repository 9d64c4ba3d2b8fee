"""Move a policy as far as a fine-tune moved it, in a random direction (session 14).

    python docs/policy/experiments/perturb_like_finetune.py --base BASE_DIR --tuned TUNED_DIR --out DIR
        [--seed 0] [--scale 1.0]

Every fine-tune of the shipped policy's weights on the expert's labels lost ID driving
(docs/policy/README.md).
If the weights sat on a knife edge, any step of that size would do the same; if not, the
direction of the fine-tune is what hurts. This writes a checkpoint of BASE's weights plus, for every
parameter tensor, Gaussian noise scaled to ``--scale`` times the norm of that tensor's change from BASE
to TUNED: the fine-tune's step sizes, a random direction. Compare them in closed loop with
``python -m da_engine.policy.select BASE_DIR TUNED_DIR DIR --trials 64``.
"""

from __future__ import annotations

import argparse

import torch

from da_engine.policy.checkpoint import load_policy, save_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="checkpoint the fine-tune started from")
    parser.add_argument("--tuned", required=True, help="the fine-tuned checkpoint (same architecture)")
    parser.add_argument("--out", required=True, help="checkpoint directory to write")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    parser.add_argument("--scale", type=float, default=1.0, help="noise norm / fine-tune step norm")
    args = parser.parse_args()
    base, tuned = load_policy(args.base), load_policy(args.tuned)
    tuned_parameters = dict(tuned.policy.named_parameters())
    generator = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        for name, parameter in base.policy.named_parameters():
            step = (tuned_parameters[name] - parameter).norm()
            noise = torch.randn(parameter.shape, generator=generator)
            parameter.add_(noise * (args.scale * step / noise.norm().clamp_min(1e-12)))
    manifest = {
        **base.manifest,
        "command": f"python docs/policy/experiments/perturb_like_finetune.py --base {args.base} --tuned "
        f"{args.tuned} --out {args.out} --seed {args.seed} --scale {args.scale}",
        "perturbed_from": {"base": base.manifest["sha256"], "tuned": tuned.manifest["sha256"]},
    }
    save_checkpoint(args.out, base.policy, manifest)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
