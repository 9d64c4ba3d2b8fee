"""Write a latent transform that paints the road shoulder as asphalt, to train with (session 13).

    python docs/policy/experiments/shoulder_as_road.py --out runs/augment/shoulder_as_road.json
        [--policy ours] [--episodes 16] [--count 64]

In the city the lane is bounded by a 15-cm edge line and then 2.1-2.5 m of asphalt parking strip; on
the ID rural road the asphalt ends at the edge line and a gravel shoulder follows. A policy trained on
ID frames learned where the asphalt ends, and in the city that puts the lane edge 2 m too far out
(README, "Policies": without the parking strip the city row doubles). This transform is the city's
strip simulated in latent space: every patch `mini` matches best to "gravel shoulder" (among DriveWorld's
class words) becomes the image feature of an ID road patch (a random one of ``--count`` patches that
best-match "road" by more than 0.02 and that no obstacle touches, from ``--episodes`` expert-driven ID
episodes of training seeds), so the asphalt runs past the edge line while the expert's labels keep
the car in the lane. Image features, not the text feature of "road": `mini`'s image and text means
are nearly orthogonal. Train with it: ``python -m da_engine.policy.train ... --augment OUT``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from da_engine.latent import ConceptBank, SwapTransform
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.network import wins_by_margin
from da_engine.policy.seeds import train_seeds
from da_engine.policy.trainer import obstacle_targets
from da_engine.world.labels import CLASS_WORDS

MARGIN = 0.02  # the gate's: "road" must beat every other class word by this cosine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="JSON file of the transform's config")
    parser.add_argument("--policy", default="ours", help="its featurizer makes the features")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--count", type=int, default=64, help="road patches in the target bank")
    args = parser.parse_args()
    loaded = load_policy(args.policy)
    model = load_model(loaded.manifest["model_id"])
    config = CollectConfig(frame_size=loaded.frame_size, record_obstacles=True)
    data = featurize_rollouts(
        loaded.featurizer(model), collect_expert_rollouts("ID", train_seeds(0, args.episodes), config)
    )
    words = ConceptBank.from_model(model, CLASS_WORDS)
    features = data.features.float()
    is_road = torch.tensor([word == "road" for word in CLASS_WORDS])
    road = wins_by_margin(features, words.embeddings, is_road, MARGIN)
    road &= ~obstacle_targets(data, loaded.policy, 1e-9).flatten(1)
    patches = features.flatten(1, 2)[road]
    picked = patches[torch.randperm(len(patches), generator=torch.Generator().manual_seed(0))[: args.count]]
    targets = ConceptBank(
        tuple(f"ID road patch {i}" for i in range(len(picked))),
        torch.nn.functional.normalize(picked, dim=-1),
        model.model_id,
    )
    transform = SwapTransform(words, targets, {"gravel shoulder": list(targets.texts)}, threshold=None)
    replaced = float(transform.apply(features).replaced.float().mean())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(transform.to_config()))
    print(
        json.dumps({"out": args.out, "road_patches": len(patches), "bank": len(picked), "replaced": replaced})
    )


if __name__ == "__main__":
    main()
