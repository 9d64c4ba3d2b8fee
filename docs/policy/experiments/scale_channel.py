"""Scale (or switch off) a trained policy's obstacle channel at deployment (session 15).

    python docs/policy/experiments/scale_channel.py CHECKPOINT --out DIR [--factor 0]

A policy trained with ``--obstacle-channel`` reads, at every token, its obstacle head's first-pass
probability times a learned vector. This writes the same weights with that vector multiplied by
``--factor`` (0: the flag no longer reaches the tokens), to ask how much of what the policy does out
of distribution comes from the flag at deployment and how much from what training changed in the rest
of the weights. Compare in closed loop with ``python -m da_engine.policy.select DIR --scenario S``.
"""

from __future__ import annotations

import argparse

import torch

from da_engine.policy.checkpoint import load_policy, save_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint trained with --obstacle-channel")
    parser.add_argument("--out", required=True, help="checkpoint directory to write")
    parser.add_argument("--factor", type=float, default=0.0, help="multiplies the channel vector")
    args = parser.parse_args()
    loaded = load_policy(args.checkpoint)
    if loaded.policy.obstacle_embedding is None:
        raise SystemExit(f"{args.checkpoint}: this policy has no obstacle channel (--obstacle-channel)")
    with torch.no_grad():
        loaded.policy.obstacle_embedding.mul_(args.factor)
    manifest = {
        **loaded.manifest,
        "command": f"python docs/policy/experiments/scale_channel.py {args.checkpoint} --out {args.out} "
        f"--factor {args.factor}",
        "channel_scaled_from": loaded.manifest["sha256"],
    }
    save_checkpoint(args.out, loaded.policy, manifest)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
