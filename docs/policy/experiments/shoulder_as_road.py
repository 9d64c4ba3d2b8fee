"""Write a latent transform that paints the road shoulder as asphalt, to train with (session 13).

    python docs/policy/experiments/shoulder_as_road.py --out runs/augment/shoulder_as_road.json
        [--policy ours] [--episodes 16] [--count 64] [--per-position] [--sources WORD ...]

In the city the lane is bounded by a 15-cm edge line and then 2.1-2.5 m of asphalt parking strip; on
the ID rural road the asphalt ends at the edge line and a gravel shoulder follows. A policy trained on
ID frames learned where the asphalt ends, and in the city that puts the lane edge 2 m too far out
(docs/policy/README.md: without the parking strip the city row doubles). This transform is the city's
strip simulated in latent space: every patch `mini` matches best to "gravel shoulder" (among DriveWorld's
class words) becomes the image feature of an ID road patch (a random one of ``--count`` patches that
best-match "road" by more than 0.02 and that no obstacle touches, from ``--episodes`` expert-driven ID
episodes of training seeds), so the asphalt runs past the edge line while the expert's labels keep
the car in the lane. Image features, not the text feature of "road": `mini`'s image and text means
are nearly orthogonal. Train with it: ``python -m da_engine.policy.train ... --augment OUT``.

``--per-position`` (session 20): a shoulder patch becomes a road patch *of its own grid position*
(``--count`` per position, fewer where the ID frames show less road; a position without any keeps its
shoulder), through the substitution rule ``same_grid_position`` this module registers. A policy keeps
its lane on each patch replaced by the mean image feature of its concept at its position (0.73 on 32
ID selection episodes) and not on the concept's mean over all positions (0.05;
`centroid_cross_modal.py`), so a road patch from elsewhere in the frame is not asphalt where the
shoulder was. Training with it must import this module first, so the rule is known when the config is
rebuilt: ``python docs/policy/experiments/shoulder_as_road.py --train ARGS...`` runs
`da_engine.policy.train` with ARGS in this process.

``--sources`` (session 28) paints the patches of other class words too, e.g. ``gravel shoulder grass
"crop field"``: all the ground beyond the edge line becomes asphalt, so no boundary past the lane
marking is left to keep the lane from.
"""

from __future__ import annotations

import argparse
import json
import re
import runpy
import sys
from pathlib import Path

import torch

from da_engine.latent import ConceptBank, Match, SwapTransform, register_rule
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.collect import CollectConfig, collect_expert_rollouts
from da_engine.policy.data import featurize_rollouts
from da_engine.policy.network import wins_by_margin
from da_engine.policy.seeds import train_seeds
from da_engine.policy.trainer import obstacle_targets
from da_engine.world.labels import CLASS_WORDS

MARGIN = 0.02  # the gate's: "road" must beat every other class word by this cosine
_POSITION = re.compile(r"^(?P<source>.+) @ r(?P<row>\d+) c(?P<col>\d+) #\d+$")


@register_rule("same_grid_position")
def same_grid_position(
    features: torch.Tensor,
    match: Match,
    source: ConceptBank,
    target: ConceptBank,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """A patch matched to source S at grid cell (i, j) of (..., H', W', D) features becomes a uniformly
    drawn target named "S @ r<i> c<j> #<k>"; -1 (kept) where no target is named so."""
    rows, cols = features.shape[-3:-1]
    options = torch.zeros(len(source), rows, cols, len(target), dtype=torch.float64)
    for index, text in enumerate(target.texts):
        named = _POSITION.match(text)
        if named and named["source"] in source.texts:
            (row,) = source.indices([named["source"]])
            options[row, int(named["row"]), int(named["col"]), index] = 1.0
    cell = torch.arange(rows)[:, None] * cols + torch.arange(cols)[None, :]
    weights = options.flatten(1, 2)[match.index.cpu(), cell.expand_as(match.index.cpu())]  # (..., K_tgt)
    uniform = torch.rand(match.index.shape, generator=generator, device=getattr(generator, "device", "cpu"))
    cdf = weights.cumsum(-1)
    total = cdf[..., -1]
    drawn = torch.searchsorted(cdf, (uniform.cpu().double() * total)[..., None], right=True)[..., 0]
    return torch.where(total > 0, drawn, torch.full_like(drawn, -1)).to(match.index.device)


def main() -> None:
    if sys.argv[1:2] == ["--train"]:  # da_engine.policy.train with the rule registered
        sys.argv = ["da_engine.policy.train", *sys.argv[2:]]
        runpy.run_module("da_engine.policy.train", run_name="__main__")
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="JSON file of the transform's config")
    parser.add_argument("--policy", default="ours", help="its featurizer makes the features")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument(
        "--count", type=int, default=64, help="road patches in the target bank (per position)"
    )
    parser.add_argument(
        "--per-position", action="store_true", help="paint with road of the same grid position"
    )
    parser.add_argument(
        "--sources",
        nargs="+",
        default=["gravel shoulder"],
        choices=CLASS_WORDS,
        metavar="WORD",
        help="class words whose patches are painted (default: gravel shoulder)",
    )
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
    shuffle = torch.Generator().manual_seed(0)
    if args.per_position:
        road = road.unflatten(1, features.shape[1:3])
        names, picked_rows = [], []
        for row in range(features.shape[1]):
            for col in range(features.shape[2]):
                here = features[:, row, col][road[:, row, col]]
                here = here[torch.randperm(len(here), generator=shuffle)[: args.count]]
                for source in args.sources:
                    names += [f"{source} @ r{row} c{col} #{k}" for k in range(len(here))]
                    picked_rows.append(here)
        patches, picked = features[road], torch.cat(picked_rows)
        mapping: str | dict[str, list[str]] = "same_grid_position"
    else:
        patches = features.flatten(1, 2)[road]
        picked = patches[torch.randperm(len(patches), generator=shuffle)[: args.count]]
        names = [f"ID road patch {i}" for i in range(len(picked))]
        mapping = dict.fromkeys(args.sources, names)
    targets = ConceptBank(tuple(names), torch.nn.functional.normalize(picked, dim=-1), model.model_id)
    transform = SwapTransform(words, targets, mapping, threshold=None)
    replaced = float(transform.apply(features).replaced.float().mean())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(transform.to_config()))
    print(
        json.dumps({"out": args.out, "road_patches": len(patches), "bank": len(picked), "replaced": replaced})
    )


if __name__ == "__main__":
    main()
