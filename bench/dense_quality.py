"""Dense and zero-shot quality of a vision-language model on DriveWorld frames never used in training.

    python -m bench.dense_quality [--model mini] [--frames 192] [--threads 1]

Measures (targets of issue 4 for the built-in model):

- zero-shot dense segmentation mIoU over the world's 20 classes at the label resolution (dataset-level
  confusion matrix, unlabelled ignored, nanmean over classes) for `masked` under several (layer, mask,
  r, stride) settings and the one-pass baselines `tokens`, `maskclip`, `naclip`: masked >= 0.60 and
  masked >= every one-pass baseline;
- image-level zero-shot accuracy for season, weather, time of day and scene: >= 0.90 each;
- open vocabulary: each held-out word of `da_engine/models/mini/heldout_words.json` (fixed before
  training, absent from every training caption) replaces its class's name in the 20-prompt
  vocabulary; it is correct when the pixels it wins are mostly of that class. The text-only score
  (word nearest its class name in MiniLM space) says how much MiniLM alone gives;
- throughput of `masked` features on 96x160 frames, batch 64, stride 16 and 8;
- the resolution ceiling: the mIoU of an oracle that knows each class's share of every patch's
  central cell, per stride; no per-patch feature can beat it, so it says how far a target is reachable
  at all on 96x160 frames.

Class names, prompt templates and attribute prompts below were fixed before looking at results.
Writes `bench/results/dense_quality.json`.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from da_engine.features import MaskSpec, dense
from da_engine.models import load_model
from da_engine.models.base import VisionLanguageModel
from da_engine.models.mini.data import ATTRIBUTES, render_labelled
from da_engine.models.mini.quality import (
    class_names,
    confusion,
    iou_per_class,
    mean_iou,
    resolution_ceiling,
    segment,
    segment_many,
    zero_shot_accuracy,
)
from da_engine.models.mini.train import EVAL_WORLD_SEED
from da_engine.models.mini.vocab import ATTRIBUTE_PHRASES, heldout_words
from da_engine.runtime import configure_cpu

RESULTS = Path(__file__).resolve().parent / "results"
MIOU_TARGET = 0.60
ATTRIBUTE_TARGET = 0.90

# (label, dense arguments). `layer=None` is the last layer L; "L-1" masks from the layer before it.
MASKED_SETTINGS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("masked L exp2 r=-10 s16", {"mask": MaskSpec("exp2"), "r": -10.0, "stride": 16}),
    ("masked L hard a=1 r=-10 s16", {"mask": MaskSpec("hard", alpha=1.0), "r": -10.0, "stride": 16}),
    ("masked L inv r=-10 s16", {"mask": MaskSpec("inv"), "r": -10.0, "stride": 16}),
    ("masked L-1 exp2 r=-10 s16", {"mask": MaskSpec("exp2"), "r": -10.0, "stride": 16, "layer": -1}),
    ("masked L exp2 r=-10 s8", {"mask": MaskSpec("exp2"), "r": -10.0, "stride": 8}),
    ("masked L hard a=1.5 r=-20 s8", {"mask": MaskSpec("hard", alpha=1.5), "r": -20.0, "stride": 8}),
    ("masked L exp2 r=-10 s4", {"mask": MaskSpec("exp2"), "r": -10.0, "stride": 4}),
    # Stride 2 is the only one whose resolution ceiling (see `resolution_ceiling`) is above the target.
    ("masked L exp2 r=-10 s2", {"mask": MaskSpec("exp2"), "r": -10.0, "stride": 2}),
)
BASELINES = ("tokens", "maskclip", "naclip")
BASELINE_STRIDES = (16, 8, 4)

# Zero-shot attribute prompts: one per value, in the bench's own wording (not the training prompts).
ATTRIBUTE_PROMPTS: dict[str, dict[str, str]] = {
    "scene": {"rural": "a driving scene in the countryside", "urban": "a driving scene in a city"},
    "season": {v: f"a driving scene in {v}" for v in ATTRIBUTE_PHRASES["season"]},
    "weather": {
        "dry": "a driving scene in dry weather",
        "rain": "a driving scene in the rain",
        "snow": "a driving scene while it is snowing",
    },
    "time": {"day": "a driving scene during the day", "night": "a driving scene at night"},
}


def _resolve(settings: dict[str, Any], depth: int) -> dict[str, Any]:
    out = dict(settings)
    if out.get("layer") is not None and out["layer"] < 0:
        out["layer"] = depth + 1 + out["layer"]
    return out


def segmentation(
    model: VisionLanguageModel, rgb: np.ndarray, labels: np.ndarray, classes: tuple[str, ...]
) -> list[dict[str, Any]]:
    text = model.encode_text(class_names(classes))
    depth = len(model.layers)
    runs: list[tuple[str, str, dict[str, Any]]] = [
        (label, "masked", _resolve(args, depth)) for label, args in MASKED_SETTINGS
    ]
    runs += [(f"{m} s{s}", m, {"stride": s}) for m in BASELINES for s in BASELINE_STRIDES]
    rows = []
    for label, method, args in runs:
        started = time.perf_counter()
        predicted = segment(model, rgb, text, method=method, **args)
        matrix = confusion(labels, predicted, len(classes))
        per_class = iou_per_class(matrix)
        rows.append(
            {
                "setting": label,
                "method": method,
                "stride": args.get("stride", model.patch_size),
                "miou": round(mean_iou(matrix), 4),
                "pixel_accuracy": round(float(np.trace(matrix) / matrix.sum()), 4),
                "per_class_iou": {
                    c: (None if np.isnan(v) else round(float(v), 4))
                    for c, v in zip(classes, per_class, strict=True)
                },
                "seconds": round(time.perf_counter() - started, 1),
            }
        )
        print(f"  {label:32s} mIoU {rows[-1]['miou']:.3f}", flush=True)
    return rows


def attributes(model: VisionLanguageModel, rgb: np.ndarray, values: dict[str, list[str]]) -> dict[str, float]:
    out = {}
    for name in ATTRIBUTES:
        options = list(ATTRIBUTE_PROMPTS[name])
        truth = [options.index(v) for v in values[name]]
        out[name] = round(
            zero_shot_accuracy(model, rgb, truth, [ATTRIBUTE_PROMPTS[name][o] for o in options]), 4
        )
    return out


def open_vocabulary(
    model: VisionLanguageModel, rgb: np.ndarray, labels: np.ndarray, classes: tuple[str, ...]
) -> dict[str, Any]:
    """Each held-out word takes its class's place in the 20-prompt vocabulary; it is correct when the
    pixels it wins are mostly of that class (`masked`, default mask, stride 8)."""
    words = heldout_words()
    names = class_names(classes)
    base = model.encode_text(names)
    word_text = model.encode_text(list(words))
    banks = [base]
    for i, target in enumerate(words.values()):
        bank = base.clone()
        bank[classes.index(target)] = word_text[i]
        banks.append(bank)
    canonical, *swapped = segment_many(model, rgb, banks, stride=8)
    present = np.bincount(labels[labels < len(classes)].ravel(), minlength=len(classes)) > 0
    text_scores = word_text @ base.T
    rows = []
    for i, ((word, target), predicted) in enumerate(zip(words.items(), swapped, strict=True)):
        slot = classes.index(target)
        won = labels[(predicted == slot) & (labels < len(classes))]
        majority = classes[int(np.bincount(won, minlength=len(classes)).argmax())] if won.size else None
        iou = iou_per_class(confusion(labels, predicted, len(classes)))[slot]
        rows.append(
            {
                "word": word,
                "target": target,
                "pixels_won": int(won.size),
                "majority_class": majority,
                "target_iou": None if np.isnan(iou) else round(float(iou), 4),
                "text_match": classes[int(text_scores[i].argmax())],
                "target_in_test_frames": bool(present[slot]),
            }
        )
    scored = [r for r in rows if r["target_in_test_frames"]]
    base_iou = iou_per_class(confusion(labels, canonical, len(classes)))
    return {
        "accuracy": round(float(np.mean([r["majority_class"] == r["target"] for r in scored])), 4),
        "text_only_accuracy": round(float(np.mean([r["text_match"] == r["target"] for r in scored])), 4),
        "mean_target_iou_word": round(float(np.nanmean([r["target_iou"] or 0.0 for r in scored])), 4),
        "mean_target_iou_class_name": round(
            float(np.nanmean([base_iou[classes.index(r["target"])] for r in scored])), 4
        ),
        "words_scored": len(scored),
        "words": rows,
    }


def throughput(model: VisionLanguageModel, rgb: np.ndarray, repeats: int = 3) -> dict[str, float]:
    batch = np.concatenate([rgb] * (64 // len(rgb) + 1))[:64]
    out = {}
    for stride in (16, 8):
        dense(model, batch[:8], stride=stride)  # warm-up
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            dense(model, batch, stride=stride)
            times.append(time.perf_counter() - started)
        out[f"stride{stride}_frames_per_s"] = round(64 / float(np.median(times)), 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description="dense and zero-shot quality on unseen DriveWorld frames")
    parser.add_argument("--model", default="mini")
    parser.add_argument("--frames", type=int, default=192)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: see TrainConfig.threads)")
    parser.add_argument("--out", type=Path, default=RESULTS / "dense_quality.json")
    args = parser.parse_args()
    configure_cpu(args.threads)
    model = load_model(args.model)
    started = time.perf_counter()
    test = render_labelled(args.frames, EVAL_WORLD_SEED)
    print(f"{args.frames} test frames (world seed {EVAL_WORLD_SEED}) in {time.perf_counter() - started:.0f}s")
    values = {name: [a[name] for a in test.attributes] for name in ATTRIBUTES}

    # What a perfect per-patch predictor scores at each stride: the target is judged against this.
    ceiling = {
        f"stride{s}": round(resolution_ceiling(test.labels, len(test.classes), model.patch_size, s), 4)
        for s in (16, 8, 4, 2)
    }
    print("resolution ceiling (oracle shares per cell): " + ", ".join(f"{k} {v}" for k, v in ceiling.items()))
    print("segmentation (zero-shot, 20 classes):")
    seg = segmentation(model, test.rgb, test.labels, test.classes)
    attr = attributes(model, test.rgb, values)
    vocab = open_vocabulary(model, test.rgb, test.labels, test.classes)
    speed = throughput(model, test.rgb)

    masked = [r for r in seg if r["method"] == "masked"]
    best_masked = max(masked, key=lambda r: r["miou"])
    best_baseline = {m: max((r for r in seg if r["method"] == m), key=lambda r: r["miou"]) for m in BASELINES}
    checks = {
        f"masked mIoU >= {MIOU_TARGET}": best_masked["miou"] >= MIOU_TARGET,
        "masked >= every one-pass baseline": all(
            best_masked["miou"] >= r["miou"] for r in best_baseline.values()
        ),
        **{f"{name} accuracy >= {ATTRIBUTE_TARGET}": acc >= ATTRIBUTE_TARGET for name, acc in attr.items()},
    }
    print()
    print(f"{'setting':34s} {'mIoU':>6s} {'pixel acc':>9s}")
    for row in seg:
        print(f"{row['setting']:34s} {row['miou']:6.3f} {row['pixel_accuracy']:9.3f}")
    print(f"\nbest masked: {best_masked['setting']} -> {best_masked['miou']:.3f}; per class:")
    print(
        "  "
        + ", ".join(
            f"{c} {'-' if v is None else f'{v:.2f}'}" for c, v in best_masked["per_class_iou"].items()
        )
    )
    print("\nzero-shot attributes: " + ", ".join(f"{k} {v:.3f}" for k, v in attr.items()))
    print(
        f"open vocabulary ({vocab['words_scored']} held-out words): accuracy {vocab['accuracy']:.3f} "
        f"(text-only reference {vocab['text_only_accuracy']:.3f})"
    )
    for row in vocab["words"]:
        mark = "ok " if row["majority_class"] == row["target"] else "-- "
        print(f"  {mark}{row['word']:14s} -> {row['majority_class']!s:12s} (want {row['target']})")
    print("masked throughput, 96x160, batch 64: " + ", ".join(f"{k} {v}" for k, v in speed.items()))
    print("\nchecks: " + ", ".join(f"{k}: {'PASS' if v else 'FAIL'}" for k, v in checks.items()))

    result = {
        "model": args.model,
        "test_frames": args.frames,
        "world_seed": EVAL_WORLD_SEED,
        "class_names": dict(zip(test.classes, class_names(test.classes), strict=True)),
        "prompt_templates": list(model.templates),
        "segmentation": seg,
        "resolution_ceiling": ceiling,
        "best_masked": best_masked["setting"],
        "attributes": attr,
        "attribute_prompts": ATTRIBUTE_PROMPTS,
        "open_vocabulary": vocab,
        "throughput": speed,
        "checks": checks,
        "machine": {"platform": platform.platform(), "threads": torch.get_num_threads()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
