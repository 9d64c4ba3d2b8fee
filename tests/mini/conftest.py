"""Tiny hand-made labelled frames and a small text tower stand-in for fast mini tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from da_engine.models.mini.captions import ObjectFact
from da_engine.models.mini.data import LabelledFrames
from da_engine.world.labels import CLASSES

SKY, ROAD, GRASS, CAR, ANIMAL = (CLASSES.index(c) for c in ("sky", "road", "grass", "car", "animal"))


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def handmade_frames(count: int = 4, height: int = 32, width: int = 48) -> LabelledFrames:
    """Sky over grass and road, one car (instance 1) and, in odd frames, a deer (instance 2)."""
    rng = np.random.default_rng(0)
    labels = np.full((count, height, width), GRASS, dtype=np.uint8)
    labels[:, : height // 3] = SKY
    labels[:, height // 2 :, width // 3 : 2 * width // 3] = ROAD
    instances = np.zeros((count, height, width), dtype=np.int32)
    objects, attributes = [], []
    for i in range(count):
        labels[i, 14:26, 18:30] = CAR
        instances[i, 14:26, 18:30] = 1
        frame_objects = {1: ObjectFact("car", "sedan", "red")}
        if i % 2:
            labels[i, 20:28, 2:12] = ANIMAL
            instances[i, 20:28, 2:12] = 2
            frame_objects[2] = ObjectFact("animal", "deer", "brown")
        labels[i, 0, 0] = 255  # one unlabelled pixel
        objects.append(frame_objects)
        attributes.append(
            {
                "scene": ("rural", "urban")[i % 2],
                "season": "winter",
                "weather": "snow",
                "time": ("day", "night")[i % 2],
            }
        )
    palette = rng.integers(0, 255, (256, 3), dtype=np.uint8)
    rgb = palette[labels]
    return LabelledFrames(rgb, labels, instances, objects, attributes, tuple(CLASSES))


class HashTextTower:
    """Deterministic stand-in for MiniLM in tests that only need *some* fixed embedding per string."""

    def __call__(self, texts: list[str]) -> torch.Tensor:
        rows = []
        for text in texts:
            seed = int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little") ^ len(text)
            rows.append(torch.randn(384, generator=torch.Generator().manual_seed(seed % (2**63))))
        return torch.nn.functional.normalize(torch.stack(rows), dim=-1)


@pytest.fixture
def frames() -> LabelledFrames:
    return handmade_frames()


@pytest.fixture
def text_tower() -> HashTextTower:
    return HashTextTower()
