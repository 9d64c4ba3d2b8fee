"""Captions and targets derived from hand-made label maps."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from da_engine.models.mini.captions import CaptionGenerator, FrameFacts, ObjectFact, class_areas, plural
from da_engine.models.mini.data import build_trainset
from da_engine.models.mini.quality import label_shares
from da_engine.models.mini.vocab import CLASS_PHRASES, check_no_heldout, fill, heldout_words
from da_engine.world.labels import CLASSES

SKY, ROAD, GRASS, CAR = (CLASSES.index(c) for c in ("sky", "road", "grass", "car"))


def test_class_areas_counts_labelled_pixels_only() -> None:
    labels = np.array([[SKY, SKY, 255], [ROAD, CAR, CAR]], dtype=np.uint8)
    assert class_areas(labels, CLASSES) == {"sky": 2, "road": 1, "car": 2}
    with pytest.raises(ValueError, match="labels"):
        class_areas(labels[0], CLASSES)


def test_frame_caption_names_attributes_and_objects() -> None:
    facts = FrameFacts(
        class_areas={"sky": 500, "road": 400, "grass": 300, "car": 50, "animal": 30},
        objects=(ObjectFact("car", "pickup truck", "red", 50), ObjectFact("animal", "deer", "brown", 30)),
        attributes={"scene": "rural", "season": "winter", "weather": "snow", "time": "night"},
    )
    captions = [CaptionGenerator(random.Random(seed)).frame_caption(facts) for seed in range(40)]
    text = " ".join(captions)
    for word in ("winter", "night", "pickup truck", "deer", "red"):
        assert word in text
    assert any(c.count(",") + c.count(" and ") >= 3 for c in captions)  # several things per caption
    assert "summer" not in text and "urban" not in text  # nothing the frame does not show


def test_captions_are_reproducible_from_the_seed() -> None:
    facts = FrameFacts({"road": 10, "tree": 5}, attributes={"time": "day"})
    first = [CaptionGenerator(random.Random(3)).frame_caption(facts) for _ in range(3)]
    assert first == [CaptionGenerator(random.Random(3)).frame_caption(facts) for _ in range(3)]


def test_fill_and_plural_read_as_english() -> None:
    assert fill("a photo of {a} {}", "orange cone") == "a photo of an orange cone"
    assert fill("a photo of {a} {}", "grass") == "a photo of grass"
    assert plural("person") == "people" and plural("bus") == "buses" and plural("car") == "cars"


def test_heldout_words_never_reach_training_texts(frames, text_tower) -> None:
    data = build_trainset(frames, text_tower, seed=0)
    check_no_heldout(data.texts)  # would raise
    with pytest.raises(ValueError, match="held-out"):
        check_no_heldout(["a road with an automobile"])
    assert set(heldout_words().values()) <= set(CLASS_PHRASES)


def test_stride_targets_are_the_central_cells() -> None:
    labels = np.full((1, 32, 32), GRASS, dtype=np.uint8)
    labels[0, 12:20, 12:20] = CAR  # exactly the central 8x8 cell of the middle stride-8 patch
    shares = label_shares(labels, len(CLASSES), patch=16, stride=8)[0]
    assert shares[1, 1, CAR] == pytest.approx(1.0)
    assert shares[0, 0, CAR] == 0 and shares[0, 1, CAR] == 0  # neighbours' cells do not overlap it
    with pytest.raises(ValueError, match="stride"):
        label_shares(labels, len(CLASSES), patch=16, stride=3)


def test_patch_shares_are_label_fractions() -> None:
    labels = np.full((1, 16, 32), GRASS, dtype=np.uint8)
    labels[0, :8, :16] = SKY
    labels[0, 0, 31] = 255
    shares = label_shares(labels, len(CLASSES), patch=16, stride=16)[0, 0]
    assert shares.shape == (2, len(CLASSES))
    assert shares[0, SKY] == pytest.approx(0.5) and shares[0, GRASS] == pytest.approx(0.5)
    assert shares[1].sum() == pytest.approx(1 - 1 / 256, abs=1e-3)  # the unlabelled pixel counts for none


def test_trainset_regions_follow_instances(frames, text_tower) -> None:
    data = build_trainset(frames, text_tower, seed=0)
    assert data.frame_texts.shape == (4, 3)
    assert data.region_frame.tolist() == [0, 1, 1, 2, 3, 3]  # the car everywhere, the deer in odd frames
    car = data.region_cover[16][0].float().view(2, 3)
    expected = torch.nn.functional.avg_pool2d(torch.from_numpy(frames.instances[0] == 1).float()[None], 16)[0]
    assert torch.allclose(car, expected, atol=1e-3)
    deer_texts = [data.texts[i] for i in data.region_texts[2].tolist()]
    assert all("deer" in t or "animal" in t for t in deer_texts)
    assert len(data.crops) >= 6 and data.crops.shape[1:] == (64, 64, 3)
