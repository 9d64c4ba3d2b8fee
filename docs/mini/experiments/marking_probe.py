"""Do `mini`'s patch features say whether a road patch holds a lane marking? (session 20)

    python docs/mini/experiments/marking_probe.py [--train-frames 192] [--test-frames 96] [--share 0.03]

`mini`'s zero-shot "lane marking" wins almost no pixel (IoU about 0 in `bench.dense_quality`), and a
policy that cannot see the lane's edge line cannot keep its lane where asphalt goes on past it (the
city's parking strip). This asks whether the information is in the features at all: on the frame grid
of the shipped `ours`'s featurizer (16-pixel patches of 96x160 frames), among patches that are at least
half road or marking, a logistic regression tells those with a marking on at least ``--share`` of
their pixels from the others; trained and scored on frames of different seeds, in ID and in the city,
against the same probe on the patch's raw pixels. An experiment, not part of the package.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score

from da_engine.models import load_model
from da_engine.policy.checkpoint import load_policy
from da_engine.policy.featurizers import Featurizer
from da_engine.runtime import configure_cpu, tune_allocator
from da_engine.world.frames import sample_frames
from da_engine.world.labels import CLASS_ID

PATCH = 16
SCENARIOS = ("rural-summer-dry-day-car", "urban-summer-dry-day-car-heldout_cars")
TRAIN_SEED, TEST_SEED = 7_100_000, 7_200_000  # outside training, validation and evaluation seeds


def road_patches(
    featurizer: Featurizer, scenario: str, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Features (P, D), pixels (P, 768) and marking share (P,) of the road patches of n frames."""
    frames = sample_frames([scenario], n=n, seed=seed)
    with torch.inference_mode():
        features = featurizer(frames.rgb)[:, : frames.rgb.shape[1] // PATCH].numpy()  # the frame's rows
    rows, cols = features.shape[1:3]

    def per_patch(array: np.ndarray) -> np.ndarray:
        tail = array.shape[3:]
        split = array.reshape(n, rows, PATCH, cols, PATCH, *tail).swapaxes(2, 3)
        return split.reshape(n, rows, cols, -1)

    labels = per_patch(frames.labels)
    marking = (labels == CLASS_ID["lane_marking"]).mean(-1)
    road = marking + (labels == CLASS_ID["road"]).mean(-1)
    keep = road >= 0.5
    return features[keep], per_patch(frames.rgb)[keep] / 255.0, marking[keep]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-frames", type=int, default=192)
    parser.add_argument("--test-frames", type=int, default=96)
    parser.add_argument("--share", type=float, default=0.03, help="marking share that makes a positive")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    configure_cpu(args.threads)
    tune_allocator()
    loaded = load_policy("ours")
    featurizer = loaded.featurizer(load_model(loaded.manifest["featurizer"]["model_id"]))
    for scenario in SCENARIOS:
        train = road_patches(featurizer, scenario, args.train_frames, TRAIN_SEED)
        test = road_patches(featurizer, scenario, args.test_frames, TEST_SEED)
        positive_train, positive_test = train[2] >= args.share, test[2] >= args.share
        report: dict[str, object] = {
            "scenario": scenario,
            "road_patches": [len(positive_train), len(positive_test)],
            "positive_share": round(float(positive_test.mean()), 3),
        }
        for name, column in (("mini", 0), ("pixels", 1)):
            probe = LogisticRegression(max_iter=2000).fit(train[column], positive_train)
            report[f"auc_{name}"] = round(
                float(roc_auc_score(positive_test, probe.decision_function(test[column]))), 3
            )
        print(json.dumps(report))


if __name__ == "__main__":
    main()
