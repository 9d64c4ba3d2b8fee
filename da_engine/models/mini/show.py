"""Picture of what the built-in model sees: `python -m da_engine.models.mini.show [--out PNG]`.

One row per unseen DriveWorld frame: the frame, its ground-truth labels, the per-pixel best-matching
class concept from `masked` features (stride 8), and similarity heat maps for a few free-form query
words (none of which needs to be a class name).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.figure import Figure  # the object API: no pyplot, no GUI backend to select
from matplotlib.patches import Rectangle

from da_engine.features import dense
from da_engine.models import load_model
from da_engine.models.mini.data import render_labelled
from da_engine.models.mini.quality import class_names, upsample_logits
from da_engine.models.mini.train import EVAL_WORLD_SEED

DEFAULT_OUT = Path("docs/mini/show.png")
DEFAULT_QUERIES = ("deer", "pickup truck", "snow", "building")


def palette(count: int) -> np.ndarray:
    """Distinct colours for `count` classes (tab20), as float RGB in [0, 1]."""
    return colormaps["tab20"](np.arange(count) % 20)[:, :3]


@torch.inference_mode()
def draw(model_id: str, frames: int, queries: tuple[str, ...], out: Path, seed: int) -> Path:
    model = load_model(model_id)
    data = render_labelled(frames, seed)
    classes = data.classes
    feats = dense(model, data.rgb, "masked", stride=8)
    height, width = data.rgb.shape[1:3]

    def maps(text: torch.Tensor) -> torch.Tensor:
        logits = torch.einsum("bhwd,cd->bchw", feats.features, text)
        return upsample_logits(logits, model.patch_size, feats.stride, (height, width))

    concept = maps(model.encode_text(class_names(classes))).argmax(1).numpy()
    heat = maps(model.encode_text(list(queries))).numpy()
    colours = palette(len(classes))
    truth = np.where(
        data.labels[..., None] < len(classes), colours[np.minimum(data.labels, len(classes) - 1)], 0
    )

    columns = 3 + len(queries)
    fig = Figure(figsize=(2.2 * columns, 1.45 * frames + 0.9))
    axes = fig.subplots(frames, columns, squeeze=False)
    for row in range(frames):
        scenario = data.attributes[row]
        panels = [
            (data.rgb[row], " ".join(scenario[k] for k in ("scene", "season", "weather", "time"))),
            (truth[row], "labels"),
            (colours[concept[row]], "best concept"),
        ]
        for col, (image, title) in enumerate(panels):
            axes[row, col].imshow(image)
            axes[row, col].set_title(title, fontsize=7)
        for q, query in enumerate(queries):
            axis = axes[row, 3 + q]
            axis.imshow(data.rgb[row])
            axis.imshow(
                heat[row, q], cmap="inferno", alpha=0.65, vmin=heat[:, q].min(), vmax=heat[:, q].max()
            )
            axis.set_title(f'"{query}"', fontsize=7)
    for axis in axes.flat:
        axis.set_xticks([])
        axis.set_yticks([])
    handles = [Rectangle((0, 0), 1, 1, color=colours[i]) for i in range(len(classes))]
    fig.legend(handles, class_names(classes), loc="lower center", ncol=10, fontsize=6, frameon=False)
    fig.suptitle(f"{model_id}: masked patch features (stride 8) on unseen DriveWorld frames", fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="mini")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--queries", nargs="+", default=list(DEFAULT_QUERIES))
    parser.add_argument("--seed", type=int, default=EVAL_WORLD_SEED, help="world seed of the frames")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    print(f"wrote {draw(args.model, args.frames, tuple(args.queries), args.out, args.seed)}")


if __name__ == "__main__":
    main()
