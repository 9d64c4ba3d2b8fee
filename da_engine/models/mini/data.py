"""The built-in model's training set: DriveWorld frames over every scenario factor, with captions.

Everything the objective reads is precomputed once from the exact label maps and kept as compact
tensors: the label maps themselves (dense targets are cut from them per step, after flips and
zooms), per-object region coverage of the patch grid at each training stride, object and scenery
crops, several captions per frame / object / crop, and the MiniLM embedding of every distinct
string (the frozen text tower is the slow part on a CPU, so each string is embedded exactly once).
"""

from __future__ import annotations

import itertools
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from da_engine.models.mini.captions import CaptionGenerator, FrameFacts, ObjectFact, class_areas
from da_engine.models.mini.vocab import (
    ATTRIBUTE_PHRASES,
    CLASS_PHRASES,
    CONCEPT_TEMPLATES,
    attribute_prompts,
    check_no_heldout,
    fill,
)

ATTRIBUTES: tuple[str, ...] = tuple(ATTRIBUTE_PHRASES)  # scene, season, weather, time
# Objects named by region features and crops: the countable things and the wall types.
REGION_KINDS = frozenset(
    {
        "car",
        "animal",
        "pedestrian",
        "cone",
        "roadblock",
        "chair",
        "house",
        "pole",
        "tree",
        "bush",
        "building",
        "fence",
    }
)
MIN_REGION_PIXELS = 24  # smaller instances are a few pixels of sprite edge, not an object
MIN_CROP_PIXELS = 64
CROP_SIZE = 64  # what the mask-crop baseline feeds the model (4 patches a side)
STUFF_WINDOW = 48
STUFF_PURITY = 0.6


@dataclass
class LabelledFrames:
    """Rendered frames with everything captions and targets are derived from."""

    rgb: np.ndarray  # (N, H, W, 3) uint8
    labels: np.ndarray  # (N, H, W) uint8 class ids, 255 unlabelled
    instances: np.ndarray  # (N, H, W) int instance ids, 0 = none
    objects: list[dict[int, ObjectFact]]  # per frame: instance id -> what it is
    attributes: list[dict[str, str]]  # per frame: scene/season/weather/time values
    classes: tuple[str, ...]  # names of the label ids


@dataclass
class TrainSet:
    """Tensors the training loop samples from (see the module docstring)."""

    classes: tuple[str, ...]
    frames: torch.Tensor  # (N, H, W, 3) uint8
    attributes: torch.Tensor  # (N, len(ATTRIBUTES)) value index per attribute
    frame_texts: torch.Tensor  # (N, K) text ids
    labels: torch.Tensor  # (N, H, W) uint8 class ids: dense targets are cut from these per step
    region_frame: torch.Tensor  # (M,) frame index
    region_cover: dict[int, torch.Tensor]  # stride -> (M, H'W') float16 pixel share of each patch
    region_group: torch.Tensor  # (M,) content id (kind, subtype, colour)
    region_texts: torch.Tensor  # (M, K) text ids
    crops: torch.Tensor  # (Mc, CROP_SIZE, CROP_SIZE, 3) uint8
    crop_group: torch.Tensor  # (Mc,) content id, disjoint from frame ids
    crop_texts: torch.Tensor  # (Mc, K) text ids
    class_bank: torch.Tensor  # (C, P) text ids of each class's phrases, -1 padded
    attribute_banks: dict[str, torch.Tensor]  # attribute -> (V, P) text ids, -1 padded
    texts: list[str]
    text_embeddings: torch.Tensor  # (S, 384) float32, unit norm
    meta: dict[str, Any] = field(default_factory=dict)

    def state(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> TrainSet:
        return cls(**state)


class TextTable:
    """Distinct strings -> ids, embedded in one batch at the end."""

    def __init__(self) -> None:
        self.ids: dict[str, int] = {}

    def add(self, text: str) -> int:
        return self.ids.setdefault(text, len(self.ids))

    def add_all(self, texts: Sequence[str]) -> list[int]:
        return [self.add(t) for t in texts]

    @property
    def texts(self) -> list[str]:
        return list(self.ids)


def region_cover(mask: np.ndarray, patch: int, stride: int) -> torch.Tensor:
    """(H, W) bool -> (H'W',) float16 share of each patch covered (as `features.masks.region_masks`)."""
    pooled = nn.functional.avg_pool2d(torch.from_numpy(mask).float()[None, None], patch, stride)
    return pooled.flatten().half()


def _square_box(ys: np.ndarray, xs: np.ndarray, shape: tuple[int, int], margin: float) -> tuple[int, ...]:
    """A square box around pixels (with context margin), shifted to stay inside the frame."""
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    side = int(max(y1 - y0, x1 - x0) * (1 + margin)) + 2
    side = min(side, *shape)
    cy, cx = (y0 + y1) // 2, (x0 + x1) // 2
    top = int(np.clip(cy - side // 2, 0, shape[0] - side))
    left = int(np.clip(cx - side // 2, 0, shape[1] - side))
    return top, left, top + side, left + side


def make_crop(rgb: np.ndarray, mask: np.ndarray, box: tuple[int, ...], blank_outside: bool) -> np.ndarray:
    """A CROP_SIZE square crop; `blank_outside` fills non-mask pixels with the crop's mean colour (the
    mask-crop baseline's input)."""
    top, left, bottom, right = box
    patch = rgb[top:bottom, left:right].astype(np.float32)
    if blank_outside:
        inside = mask[top:bottom, left:right]
        patch[~inside] = patch.reshape(-1, 3).mean(0)
    tensor = torch.from_numpy(patch).permute(2, 0, 1)[None]
    resized = nn.functional.interpolate(
        tensor, size=(CROP_SIZE, CROP_SIZE), mode="bilinear", align_corners=False, antialias=True
    )
    return resized[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def _pad_ids(rows: list[list[int]]) -> torch.Tensor:
    width = max(len(r) for r in rows)
    return torch.tensor([r + [-1] * (width - len(r)) for r in rows], dtype=torch.int64)


def build_trainset(
    frames: LabelledFrames,
    embed: Callable[[list[str]], torch.Tensor],
    seed: int,
    patch: int = 16,
    strides: tuple[int, ...] = (16, 8, 4),
    captions_per_item: int = 3,
    max_regions: int = 6,
    stuff_crops_per_frame: int = 1,
) -> TrainSet:
    """Captions, targets, regions and crops of rendered frames; `embed` is the frozen text tower."""
    classes = frames.classes
    if captions_per_item < 1:
        raise ValueError(f"captions_per_item must be >= 1, got {captions_per_item}")
    rng = random.Random(seed)
    gen = CaptionGenerator(rng)
    table = TextTable()
    groups: dict[tuple[str, ...], int] = {}
    num = len(frames.rgb)
    frame_texts, attributes = [], []
    region_frame, region_group, region_texts, region_masks = [], [], [], []
    crops, crop_group, crop_texts = [], [], []
    for i in range(num):
        labels, inst = frames.labels[i], frames.instances[i]
        objects = frames.objects[i]
        areas = np.bincount(inst.ravel(), minlength=max(objects, default=0) + 1)
        visible = {
            k: ObjectFact(o.kind, o.subtype, o.colour, int(areas[k]))
            for k, o in objects.items()
            if k < len(areas) and areas[k] > 0
        }
        facts = FrameFacts(class_areas(labels, classes), tuple(visible.values()), frames.attributes[i])
        frame_texts.append(table.add_all([gen.frame_caption(facts) for _ in range(captions_per_item)]))
        attributes.append([list(ATTRIBUTE_PHRASES[a]).index(facts.attributes[a]) for a in ATTRIBUTES])
        ranked = sorted(
            (k for k, o in visible.items() if o.kind in REGION_KINDS and o.area >= MIN_REGION_PIXELS),
            key=lambda k: -visible[k].area,
        )
        for k in ranked[:max_regions]:
            obj = visible[k]
            mask = inst == k
            key = ("object", obj.kind, obj.subtype or "", obj.colour or "")
            group = groups.setdefault(key, len(groups))
            texts = table.add_all([gen.object_caption(obj) for _ in range(captions_per_item)])
            region_frame.append(i)
            region_group.append(group)
            region_texts.append(texts)
            region_masks.append(mask)
            if obj.area >= MIN_CROP_PIXELS:
                ys, xs = np.nonzero(mask)
                box = _square_box(ys, xs, mask.shape, margin=rng.uniform(0.1, 0.6))
                crops.append(make_crop(frames.rgb[i], mask, box, blank_outside=rng.random() < 0.5))
                crop_group.append(group)
                crop_texts.append(texts)
        for _ in range(stuff_crops_per_frame):
            crop = _stuff_crop(frames.rgb[i], labels, classes, rng)
            if crop is not None:
                image, name = crop
                crops.append(image)
                crop_group.append(groups.setdefault(("stuff", name), len(groups)))
                crop_texts.append(table.add_all([gen.class_caption(name) for _ in range(captions_per_item)]))

    class_bank = [
        table.add_all([fill(t, p) for p in CLASS_PHRASES[c] for t in CONCEPT_TEMPLATES]) for c in classes
    ]
    attribute_banks = {
        a: _pad_ids([table.add_all(attribute_prompts(a, v)) for v in ATTRIBUTE_PHRASES[a]])
        for a in ATTRIBUTES
    }
    texts = table.texts
    check_no_heldout(texts)
    started = time.perf_counter()
    embeddings = embed(texts).float()
    embed_seconds = time.perf_counter() - started

    height, width = frames.labels.shape[1:]
    covers = {
        s: torch.stack([region_cover(m, patch, s) for m in region_masks])
        if region_masks
        else torch.zeros(0, ((height - patch) // s + 1) * ((width - patch) // s + 1), dtype=torch.float16)
        for s in strides
    }
    return TrainSet(
        classes=classes,
        frames=torch.from_numpy(np.ascontiguousarray(frames.rgb)),
        attributes=torch.tensor(attributes, dtype=torch.int64),
        frame_texts=torch.tensor(frame_texts, dtype=torch.int64),
        labels=torch.from_numpy(np.ascontiguousarray(frames.labels)),
        region_frame=torch.tensor(region_frame, dtype=torch.int64),
        region_cover=covers,
        region_group=torch.tensor(region_group, dtype=torch.int64),
        region_texts=torch.tensor(region_texts, dtype=torch.int64).reshape(-1, captions_per_item),
        crops=torch.from_numpy(np.stack(crops))
        if crops
        else torch.zeros(0, CROP_SIZE, CROP_SIZE, 3, dtype=torch.uint8),
        crop_group=torch.tensor(crop_group, dtype=torch.int64),
        crop_texts=torch.tensor(crop_texts, dtype=torch.int64).reshape(-1, captions_per_item),
        class_bank=_pad_ids(class_bank),
        attribute_banks=attribute_banks,
        texts=texts,
        text_embeddings=embeddings,
        meta={
            "frames": num,
            "regions": len(region_frame),
            "crops": len(crops),
            "texts": len(texts),
            "embed_seconds": round(embed_seconds, 1),
        },
    )


def _stuff_crop(
    rgb: np.ndarray, labels: np.ndarray, classes: tuple[str, ...], rng: random.Random
) -> tuple[np.ndarray, str] | None:
    """A window mostly of one scenery class (its caption is that class), or None if none is found."""
    height, width = labels.shape
    present = [c for c in np.unique(labels) if c < len(classes)]
    if not present:
        return None
    for _ in range(4):  # a few tries: thin classes rarely fill a window
        cls = int(rng.choice(present))
        ys, xs = np.nonzero(labels == cls)
        pick = rng.randrange(len(ys))
        top = int(np.clip(ys[pick] - STUFF_WINDOW // 2, 0, height - STUFF_WINDOW))
        left = int(np.clip(xs[pick] - STUFF_WINDOW // 2, 0, width - STUFF_WINDOW))
        window = labels[top : top + STUFF_WINDOW, left : left + STUFF_WINDOW] == cls
        if window.mean() >= STUFF_PURITY:
            box = (top, left, top + STUFF_WINDOW, left + STUFF_WINDOW)
            return make_crop(rgb, labels == cls, box, blank_outside=rng.random() < 0.5), classes[cls]
    return None


def all_scenarios() -> list[Any]:
    """Every combination of DriveWorld's scenario factors (the foundation model sees all of them)."""
    from da_engine.world import ACTORS, CAR_SETS, SCENES, SEASONS, TIMES, WEATHERS, Scenario

    return [
        Scenario(*combo) for combo in itertools.product(SCENES, SEASONS, WEATHERS, TIMES, ACTORS, CAR_SETS)
    ]


def render_labelled(count: int, seed: int) -> LabelledFrames:
    """`count` DriveWorld frames at 96x160, each of a scenario drawn uniformly over every factor."""
    from da_engine.world import CLASSES, sample_frames

    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count must be a positive int, got {count!r}")
    pool = all_scenarios()
    rng = np.random.default_rng([seed, 7])  # scenario draw, separate from the world's own streams
    scenarios = [pool[i] for i in rng.integers(len(pool), size=count)]
    batch = sample_frames(scenarios, n=count, seed=seed, height=96, width=160)
    objects = [
        {inst.id: ObjectFact(inst.kind, inst.subtype, inst.colour, inst.pixels) for inst in frame}
        for frame in batch.instance_meta
    ]
    attributes = [{name: getattr(sc, name) for name in ATTRIBUTES} for sc in batch.scenario]
    return LabelledFrames(batch.rgb, batch.labels, batch.instances, objects, attributes, tuple(CLASSES))
