"""How much season a DriveWorld frame shows: supervised readers beside `mini`'s zero-shot (session 12).

    python docs/mini/experiments/season_observability.py [--train-frames 6144] [--epochs 12] [--threads 1]

`bench.dense_quality` asks `mini` for the season of 192 unseen frames (world seed 900,002) zero-shot and
gets 0.859 against a 0.90 target, with every winter frame right and spring, summer and fall confused,
mostly in the city. This script asks whether the frames carry the season at all, by training readers
that are *told* the answer, on labelled frames from world seeds that neither `mini`'s training nor the
benchmark use, and scoring them on the benchmark's own 192 frames:

- a logistic regression on pixels (a 12x20 thumbnail and a 512-bin colour histogram);
- a logistic regression on `mini`'s whole-frame image embedding (what the model keeps of the frame);
- a small CNN on the frames at half resolution (four conv blocks, the best of ``--epochs`` on a
  validation set).

Each is split by scene: in the city the only season cues are a few street trees and the sky's tint.
An experiment, not part of the package; supervised readers are not an upper bound, only a reference.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from torch import nn

from bench.dense_quality import ATTRIBUTE_PROMPTS
from da_engine.models import load_model
from da_engine.models.base import VisionLanguageModel
from da_engine.models.mini.data import LabelledFrames, render_labelled
from da_engine.models.mini.quality import zero_shot_predictions
from da_engine.models.mini.train import EVAL_WORLD_SEED

SEASONS = ("spring", "summer", "fall", "winter")
TRAIN_WORLD_SEED = 920_000  # labelled frames for the readers: outside mini's training, validation, benchmark
VAL_WORLD_SEED = 930_000
CHUNK = 1024  # frames rendered per world seed


def seasons(frames: LabelledFrames) -> np.ndarray:
    return np.array([SEASONS.index(a["season"]) for a in frames.attributes])


def pixel_features(rgb: np.ndarray) -> np.ndarray:
    x = torch.from_numpy(rgb).float().permute(0, 3, 1, 2) / 255
    thumbnail = nn.functional.adaptive_avg_pool2d(x, (12, 20)).flatten(1).numpy()
    bins = (rgb // 32).astype(np.int64)
    index = (bins[..., 0] * 64 + bins[..., 1] * 8 + bins[..., 2]).reshape(len(rgb), -1)
    histogram = np.stack([np.bincount(i, minlength=512) for i in index]) / index.shape[1]
    return np.concatenate([thumbnail, np.sqrt(histogram)], 1)


def image_embeddings(model: VisionLanguageModel, rgb: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        batches = [model.encode_image(rgb[i : i + 64]) for i in range(0, len(rgb), 64)]
    return torch.cat(batches).float().numpy()


def logistic(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray) -> np.ndarray:
    reader = make_pipeline(StandardScaler(), LogisticRegression(C=0.5, max_iter=3000))
    return reader.fit(train_x, train_y).predict(test_x)


def cnn(
    train_rgb: np.ndarray, train_y: np.ndarray, val: LabelledFrames, test: LabelledFrames, epochs: int
) -> np.ndarray:
    torch.manual_seed(0)

    def block(i: int, o: int) -> list[nn.Module]:
        return [nn.Conv2d(i, o, 3, padding=1), nn.BatchNorm2d(o), nn.ReLU(), nn.MaxPool2d(2)]

    net = nn.Sequential(
        *block(3, 32), *block(32, 64), *block(64, 96), *block(96, 128),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(0.2), nn.Linear(128, len(SEASONS)),
    )  # fmt: skip

    def tensor(rgb: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous()

    def logits(x: torch.Tensor) -> torch.Tensor:
        return net(nn.functional.avg_pool2d(x.float() / 255 - 0.5, 2))

    def predict(x: torch.Tensor) -> np.ndarray:
        net.eval()
        with torch.inference_mode():
            out = torch.cat([logits(x[i : i + 256]).argmax(1) for i in range(0, len(x), 256)]).numpy()
        net.train()
        return out

    x, y = tensor(train_rgb), torch.from_numpy(train_y)
    val_x, val_y = tensor(val.rgb), seasons(val)
    optimiser = torch.optim.AdamW(net.parameters(), 2e-3, weight_decay=1e-4)
    best, best_state = -1.0, net.state_dict()
    for epoch in range(epochs):
        for rows in torch.randperm(len(x)).split(64):
            batch = x[rows].flip(3) if torch.rand(()) < 0.5 else x[rows]  # mirror: season has no side
            loss = nn.functional.cross_entropy(logits(batch), y[rows])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        accuracy = float(np.mean(predict(val_x) == val_y))
        print(f"  cnn epoch {epoch}: val {accuracy:.3f}", flush=True)
        if accuracy > best:
            best, best_state = accuracy, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    return predict(tensor(test.rgb))


def zero_shot(model: VisionLanguageModel, rgb: np.ndarray) -> np.ndarray:
    """The benchmark's own zero-shot reading (`bench.dense_quality.attributes`)."""
    return zero_shot_predictions(model, rgb, [ATTRIBUTE_PROMPTS["season"][s] for s in SEASONS])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-frames", type=int, default=6 * CHUNK)
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model("mini")
    chunks = range(-(-args.train_frames // CHUNK))
    parts = [render_labelled(CHUNK, TRAIN_WORLD_SEED + k) for k in chunks]
    train_rgb = np.concatenate([p.rgb for p in parts])[: args.train_frames]
    train_y = np.concatenate([seasons(p) for p in parts])[: args.train_frames]
    val, test = render_labelled(256, VAL_WORLD_SEED), render_labelled(192, EVAL_WORLD_SEED)
    truth, scene = seasons(test), np.array([a["scene"] for a in test.attributes])
    predictions = {
        "mini zero-shot (bench.dense_quality)": zero_shot(model, test.rgb),
        "logistic regression on pixels": logistic(
            pixel_features(train_rgb), train_y, pixel_features(test.rgb)
        ),
        "logistic regression on mini's image embedding": logistic(
            image_embeddings(model, train_rgb), train_y, image_embeddings(model, test.rgb)
        ),
        "CNN on pixels (half resolution)": cnn(train_rgb, train_y, val, test, args.epochs),
    }
    rows = {
        name: {
            "all": round(float(np.mean(p == truth)), 3),
            **{s: round(float(np.mean((p == truth)[scene == s])), 3) for s in ("rural", "urban")},
        }
        for name, p in predictions.items()
    }
    result = {"train_frames": len(train_rgb), "test_frames": len(test.rgb), "season_accuracy": rows}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
