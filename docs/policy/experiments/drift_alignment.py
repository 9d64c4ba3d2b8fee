"""Does language name the direction of `mini`'s drift out of distribution? (session 21)

    python docs/policy/experiments/drift_alignment.py [--frames 48] [--threads 2]

For each paper row below, the shift of the mean image feature of the patches `mini` matches to "road"
(and of all patches) between ID frames and frames of that row (DriveWorld frames of one fixed seed, the
policy's featurizer), against the difference of the text features of word pairs that name the
condition. In 384 dimensions unrelated directions sit near cosine 0. Prints one line per pair, and the
share of each shift's squared length inside the span of `da_engine.policy.drift.DEFAULT_PAIRS`'s text
differences (what the packaged drift removal can take out), and inside the span of the same six
differences taken between `mini`'s attribute prompts (session 22, `flag_context.py --variant
prompt-drift`).
An experiment, not part of the package.
"""

from __future__ import annotations

import argparse

import torch
from flag_context import prompt_directions
from torch.nn.functional import cosine_similarity

from da_engine.latent import ConceptBank, match
from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.drift import DEFAULT_PAIRS, drift_directions
from da_engine.policy.featurizers import Featurizer
from da_engine.world.frames import sample_frames
from da_engine.world.scenario import ID_SCENARIO, PAPER_SCENARIOS, Scenario

FRAME_SEED = 777  # neither a training, a selection nor an evaluation reset seed of the policies
PAIRS = {
    "USDDC": [("a country road", "a city street"), ("road", "city road"), ("rural", "urban")],
    "RSDNC": [("road", "road at night"), ("day", "night"), ("a photo by day", "a photo at night")],
    "RWSDC": [("road", "snowy road"), ("summer", "winter"), ("dry road", "road covered in snow")],
    "RFDDC": [("road", "road in fall"), ("summer", "autumn")],
    "USRDC": [("road", "wet road"), ("dry", "rain"), ("a country road", "a city street in the rain")],
}
WORDS = ["road", "sky", "grass", "tree", "building", "sidewalk", "gravel shoulder", "car"]


def means(
    featurizer: Featurizer, size: tuple[int, int], bank: ConceptBank, scenario: Scenario, n: int
) -> tuple[torch.Tensor, ...]:
    """Mean feature of the road patches and of all patches of ``n`` frames of ``scenario``."""
    height, width = size
    frames = sample_frames([scenario], n=n, seed=FRAME_SEED, height=height, width=width)
    with torch.inference_mode():
        grids = featurizer(frames.rgb)
    road = match(grids, bank).index == bank.texts.index("road")
    return grids[road].mean(0), grids.flatten(0, -2).mean(0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_policy("ours")
    model = load_model(loaded.manifest["featurizer"]["model_id"])
    featurizer = loaded.featurizer(model)
    bank = ConceptBank.from_model(model, WORDS)
    bases = {
        "the default pairs": drift_directions(model, DEFAULT_PAIRS),
        "attribute prompts": prompt_directions(model),
    }
    id_road, id_all = means(featurizer, loaded.frame_size, bank, ID_SCENARIO, args.frames)
    for row, pairs in PAIRS.items():
        road, everything = means(featurizer, loaded.frame_size, bank, PAPER_SCENARIOS[row], args.frames)
        print(f"{row}: road cosine to ID road {float(cosine_similarity(road, id_road, dim=0)):.3f}")
        for name, basis in bases.items():
            shares = [
                float(((shift @ basis.T) ** 2).sum() / (shift**2).sum())
                for shift in (road - id_road, everything - id_all)
            ]
            print(f"  share of the shift in the span of {name}: road {shares[0]:.3f}, all {shares[1]:.3f}")
        for before, after in pairs:
            text = ConceptBank.from_model(model, [before, after]).embeddings
            direction = text[1] - text[0]
            on_road = cosine_similarity(direction, road - id_road, dim=0)
            on_all = cosine_similarity(direction, everything - id_all, dim=0)
            print(f"  {before!r} -> {after!r}: road {float(on_road):.3f}, all patches {float(on_all):.3f}")


if __name__ == "__main__":
    main()
