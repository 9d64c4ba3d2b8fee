"""Where the background gate replaces patches: share of obstacle-free patches gated (session 16).

    python docs/policy/experiments/gated_share.py [CKPT] [--scenarios ID RWSDC USDDC] [--episodes 2]
        [--threads 1]

Expert-driven episodes of training seeds, recorded with label maps. Prints, for each scenario, the
share of the patches no obstacle touches that the gated checkpoint (default: the shipped ``ours``)
replaces by its background token: in the lane box ahead (frame rows 4-5, columns 3-6 of the 6x10
frame grid, where the road is while the car keeps its lane) and per row of the token grid (the frame's
rows, then the fovea's). Asks whether snow makes the gate read the lane ahead as roadside.
"""

from __future__ import annotations

import argparse

import torch

from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.seeds import train_seeds
from da_engine.policy.trainer import obstacle_targets

LANE_ROWS, LANE_COLUMNS = slice(4, 6), slice(3, 7)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", nargs="?", default="ours", help="a gated checkpoint")
    parser.add_argument("--scenarios", nargs="+", default=["ID", "RWSDC", "USDDC"])
    parser.add_argument("--episodes", type=int, default=2, help="expert episodes per scenario")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_policy(args.checkpoint)
    policy = loaded.policy
    if not policy.config.gate_vocabulary:
        raise ValueError(f"{args.checkpoint}: no background gate (add one: python -m da_engine.policy.gate)")
    featurizer = loaded.featurizer(load_model(loaded.manifest["model_id"]))
    config = CollectConfig(frame_size=loaded.frame_size, record_obstacles=True)
    for scenario in args.scenarios:
        data = featurize_rollouts(
            featurizer, collect_expert_rollouts(scenario, train_seeds(0, args.episodes), config)
        )
        free = ~obstacle_targets(data, policy, 1e-9)  # (N, H', W'): no obstacle pixel in the token
        with torch.no_grad():
            gated = torch.cat(
                [policy.background_mask(data.features[i : i + 256].float()) for i in range(0, len(data), 256)]
            ).view(free.shape)
        lane_free, lane_gated = free[:, LANE_ROWS, LANE_COLUMNS], gated[:, LANE_ROWS, LANE_COLUMNS]
        rows = " ".join(f"{float(gated[:, r][free[:, r]].float().mean()):.2f}" for r in range(free.shape[1]))
        lane = float(lane_gated[lane_free].float().mean())
        print(f"{scenario}: lane box {lane:.3f}; per row {rows}")


if __name__ == "__main__":
    main()
