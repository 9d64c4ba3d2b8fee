"""What a text-reading policy reads: the word each patch becomes, by what was drawn there (session 31).

    python docs/policy/experiments/words_read.py [--policy ours_text] [--frames 96] [--behind WORD] ROW ...

ROW is a paper row (ID, RWSDC, ...) or a real-car obstacle (Pedestrian, Cone, ...). For each row it
renders ``--frames`` labelled frames (`da_engine.world.frames.sample_frames`, seed 7), featurizes them with
the policy's own featurizer (frame grid plus fovea) and prints, for every class that is the majority
label of some token, the share of those tokens read as each word (the policy's `text_basis`, best
match); then the same for the tokens an obstacle (car, animal, pedestrian, cone, roadblock, chair,
house) covers by 2-20 % and by >= 20 % of their cell. Session 31 read from it why snow needs all the
ground swapped for "snow", and that `mini` reads no small obstacle as its own word. ``--behind WORD``
also prints how far WORD's similarity lies below the best word's, on the tokens an obstacle covers by
>= 20 % and on those it does not touch (session 33: "car" is a near tie on an animal's tokens).
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch

from da_engine.policy.checkpoint import load_policy
from da_engine.world.frames import sample_frames
from da_engine.world.labels import CLASS_ID, CLASSES
from da_engine.world.scenario import PAPER_SCENARIOS, REAL_CAR_SCENARIOS

OBSTACLES = ("car", "animal", "pedestrian", "cone", "roadblock", "chair", "house")
ROWS = {**PAPER_SCENARIOS, **REAL_CAR_SCENARIOS}


def token_cells(per_pixel: np.ndarray, top: int, left: int, height: int, width: int, zoom: int) -> np.ndarray:
    """(N, rows, cols, 256) cells of a (N, H, W) map: frame grid, then fovea (the featurizer's tokens)."""
    fovea = per_pixel[:, top : top + height, left : left + width].repeat(zoom, 1).repeat(zoom, 2)

    def cells(image: np.ndarray) -> np.ndarray:
        n, h, w = image.shape
        rows, cols = h // 16, w // 16
        blocks = image[:, : rows * 16, : cols * 16].reshape(n, rows, 16, cols, 16)
        return blocks.transpose(0, 1, 3, 2, 4).reshape(n, rows, cols, 256)

    return np.concatenate([cells(per_pixel), cells(fovea)], axis=1)


def shares(words: np.ndarray, vocabulary: tuple[str, ...]) -> str:
    counts = Counter(vocabulary[w] for w in words).most_common(5)
    return ", ".join(f"{word} {n / len(words):.2f}" for word, n in counts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rows", nargs="+", choices=sorted(ROWS), metavar="ROW")
    parser.add_argument("--policy", default="ours_text")
    parser.add_argument("--frames", type=int, default=96)
    parser.add_argument(
        "--behind", metavar="WORD", help="a word of the vocabulary whose gap to the best to print"
    )
    args = parser.parse_args()
    loaded = load_policy(args.policy)
    if not loaded.policy.config.text_vocabulary:
        raise SystemExit(f"{args.policy} reads no text (PolicyConfig.text_vocabulary is empty)")
    featurizer, basis = loaded.featurizer(), loaded.policy.text_basis
    vocabulary = loaded.policy.config.text_vocabulary
    if args.behind is not None and args.behind not in vocabulary:
        raise SystemExit(f"--behind: {args.behind!r} is not one of the policy's words {list(vocabulary)}")
    fovea = (*featurizer.fovea, featurizer.fovea_zoom)
    for row in args.rows:
        frames = sample_frames([ROWS[row]], args.frames, seed=7)
        similarity = (featurizer.featurize(frames.rgb).float() @ basis.T).numpy()
        words = similarity.argmax(-1)
        labels = token_cells(frames.labels, *fovea)
        majority = np.apply_along_axis(lambda cell: np.bincount(cell).argmax(), -1, labels)
        print(f"== {row}")
        for label in np.unique(majority):
            read = words[majority == label]
            print(f"  {CLASSES[label]:13s} {len(read):5d} tokens: {shares(read, vocabulary)}")
        cover = np.isin(labels, [CLASS_ID[name] for name in OBSTACLES]).mean(-1)
        for low, high in ((0.02, 0.2), (0.2, 1.01)):
            read = words[(cover >= low) & (cover < high)]
            if len(read):
                share = f"{low:.0%}-{min(high, 1):.0%}"
                print(f"  obstacle {share} {len(read):5d} tokens: {shares(read, vocabulary)}")
        if args.behind is not None:
            gap = similarity.max(-1) - similarity[..., vocabulary.index(args.behind)]
            print(
                f"  {args.behind!r} below the best word (median cosine): obstacle >= 20 % "
                f"{np.median(gap[cover >= 0.2]):.3f}, no obstacle {np.median(gap[cover == 0]):.3f}"
            )


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
