from __future__ import annotations

import numpy as np
import pytest

from da_engine.world import CLASS_ID, CLASSES, PAPER_SCENARIOS, sample_frames


@pytest.fixture(scope="module")
def frames():
    return sample_frames(list(PAPER_SCENARIOS.values()), 30, seed=7, height=48, width=80, depth=True)


def test_shapes_and_scenarios(frames) -> None:
    assert len(frames) == 30
    assert frames.rgb.shape == (30, 48, 80, 3) and frames.rgb.dtype == np.uint8
    assert frames.labels.shape == (30, 48, 80) and frames.labels.dtype == np.uint8
    assert frames.instances.shape == (30, 48, 80) and np.issubdtype(frames.instances.dtype, np.integer)
    rows = list(PAPER_SCENARIOS.values())
    assert frames.scenario == [rows[i % 15] for i in range(30)]
    assert frames.labels.max() < len(CLASSES)
    assert frames.depth.shape == (30, 48, 80)
    assert sample_frames(rows[:1], 1, seed=0, height=48, width=80).depth is None


def test_deterministic_and_prefix_stable(frames) -> None:
    again = sample_frames(list(PAPER_SCENARIOS.values()), 4, seed=7, height=48, width=80)
    assert np.array_equal(again.rgb, frames.rgb[:4]) and np.array_equal(again.labels, frames.labels[:4])
    other = sample_frames(list(PAPER_SCENARIOS.values()), 4, seed=8, height=48, width=80)
    assert not np.array_equal(other.rgb, frames.rgb[:4])


def test_instance_metadata_matches_the_maps(frames) -> None:
    for b, meta in enumerate(frames.instance_meta):
        listed = {inst.id for inst in meta}
        present = set(np.unique(frames.instances[b]).tolist()) - {0}
        assert listed == present
        for inst in meta:
            mask = frames.instances[b] == inst.id
            assert inst.pixels == mask.sum()
            assert np.all(frames.labels[b][mask] == CLASS_ID[inst.kind])
            assert inst.distance == pytest.approx(float(frames.depth[b][mask].min()))
            assert inst.colour and inst.subtype
        # Stuff classes carry no instance.
        stuff = np.isin(frames.labels[b], [CLASS_ID[c] for c in ("sky", "road", "grass", "snow", "sidewalk")])
        assert np.all(frames.instances[b][stuff] == 0)


def test_actors_are_often_close(frames) -> None:
    kinds = {"car", "animal"}
    close = [
        any(i.kind in kinds and i.distance < 25.0 and i.pixels >= 4 for i in meta)
        for meta in frames.instance_meta
    ]
    assert sum(close) >= 6
    heldout = {"pickup truck", "sports car", "minibus", "jeep"}
    subtypes = {i.subtype for meta in frames.instance_meta for i in meta}
    assert subtypes & heldout and subtypes & {"deer", "cow", "dog", "horse", "moose", "sheep"}


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scenarios": [], "n": 2}, "scenarios"),
        ({"scenarios": ["rural-summer-dry-day-tank"], "n": 2}, "actor"),
        ({"scenarios": list(PAPER_SCENARIOS.values()), "n": 0}, "n must"),
        ({"scenarios": list(PAPER_SCENARIOS.values()), "n": 2, "width": 4}, "Camera.width"),
    ],
)
def test_bad_input(kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        sample_frames(seed=0, **kwargs)
