"""Does the class prompt set move `mini`'s zero-shot segmentation? (session 26)

`bench.dense_quality` names each class by one word in one template ("a photo of a road."). CLIP's
zero-shot recipe averages a class's text embeddings over several prompts. Three prompt sets, fixed
before any result was seen, are scored on the bench's own 192 test frames from one dense pass each:

* ``single``: the bench's class word in the default template (what the bench reports);
* ``templates``: the same word in `da_engine.models.text.ENSEMBLE_TEMPLATES` (7 generic templates);
* ``phrases``: every phrase `mini`'s captions use for the class (`CLASS_PHRASES`) in every concept
  template of its training captions (`CONCEPT_TEMPLATES`), the vocabulary it was aligned to.

A class's embedding is the normalised mean of its prompts' normalised embeddings. The script also
scores the season prompts the same three ways (the one image-level attribute below target).

    python docs/mini/experiments/prompt_sets.py [--frames 192] [--strides 8 4]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from da_engine.features import MaskSpec
from da_engine.models import ENSEMBLE_TEMPLATES, load_model
from da_engine.models.base import VisionLanguageModel
from da_engine.models.mini.data import render_labelled
from da_engine.models.mini.quality import class_names, confusion, iou_per_class, segment_many
from da_engine.models.mini.train import EVAL_WORLD_SEED
from da_engine.models.mini.vocab import ATTRIBUTE_PHRASES, CLASS_PHRASES, CONCEPT_TEMPLATES, fill
from da_engine.runtime import configure_cpu


def mean_embedding(model: VisionLanguageModel, prompts: list[str]) -> torch.Tensor:
    """(D,) normalised mean of the prompts' normalised text embeddings."""
    text = model.encode_text(list(dict.fromkeys(prompts)), templates=["{}"]).float()
    return torch.nn.functional.normalize(text.mean(0), dim=0)


def class_banks(model: VisionLanguageModel, classes: tuple[str, ...]) -> dict[str, torch.Tensor]:
    names = class_names(classes)
    return {
        "single": model.encode_text(names).float(),
        "templates": torch.stack(
            [mean_embedding(model, [t.replace("{}", n) for t in ENSEMBLE_TEMPLATES]) for n in names]
        ),
        "phrases": torch.stack(
            [
                mean_embedding(model, [fill(t, p) for p in CLASS_PHRASES[c] for t in CONCEPT_TEMPLATES])
                for c in classes
            ]
        ),
    }


def season_accuracy(model: VisionLanguageModel, rgb: np.ndarray, seasons: list[str]) -> dict[str, float]:
    options = list(ATTRIBUTE_PHRASES["season"])
    truth = np.array([options.index(s) for s in seasons])
    images = torch.cat([model.encode_image(rgb[i : i + 64]) for i in range(0, len(rgb), 64)]).float()
    sets = {
        "single": [[f"a driving scene in {v}"] for v in options],
        "templates": [
            [f"a driving scene in {v}", f"a photo of a road in {v}", f"a road in {v}"] for v in options
        ],
        "phrases": [
            [f"{head}, {p}" for head in ("a road", "a driving scene", "a photo of a road") for p in phrases]
            for phrases in ATTRIBUTE_PHRASES["season"].values()
        ],
    }
    out = {}
    for name, prompts in sets.items():
        text = torch.stack([mean_embedding(model, p) for p in prompts])
        out[name] = round(float(np.mean((images @ text.T).argmax(1).numpy() == truth)), 4)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=192)
    parser.add_argument("--strides", type=int, nargs="+", default=[8, 4])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    configure_cpu(args.threads)
    model = load_model("mini")
    test = render_labelled(args.frames, EVAL_WORLD_SEED)
    banks = class_banks(model, test.classes)
    report: dict[str, object] = {"frames": args.frames, "world_seed": EVAL_WORLD_SEED, "segmentation": {}}
    for stride in args.strides:
        started = time.perf_counter()
        predicted = segment_many(
            model, test.rgb, list(banks.values()), mask=MaskSpec("exp2"), r=-10.0, stride=stride
        )
        for name, pred in zip(banks, predicted, strict=True):
            per_class = iou_per_class(confusion(test.labels, pred, len(test.classes)))
            row = {
                "miou": round(float(np.nanmean(per_class)), 4),
                "per_class_iou": {
                    c: None if np.isnan(v) else round(float(v), 4)
                    for c, v in zip(test.classes, per_class, strict=True)
                },
            }
            report["segmentation"][f"masked L exp2 r=-10 s{stride} {name}"] = row  # type: ignore[index]
            print(f"stride {stride:2d} {name:9s} mIoU {row['miou']:.4f}", flush=True)
        print(f"  ({time.perf_counter() - started:.0f} s)", flush=True)
    report["season"] = season_accuracy(model, test.rgb, [a["season"] for a in test.attributes])
    print("season accuracy:", report["season"])
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
