"""Captions from exact label maps: what a web caption would say, derived from ground truth.

A frame is summarised as `FrameFacts` (per-class pixel areas, the objects with their subtype and
colour, the scenario attributes); captions are sampled from those facts with varied templates,
synonyms, several objects per caption and attribute phrases, so the locked text tower sees many
phrasings of the same content. All sampling goes through an explicit `random.Random` (reproducible).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import numpy as np

from da_engine.models.mini.vocab import ATTRIBUTE_PHRASES, CLASS_PHRASES, CONCEPT_TEMPLATES, article, fill

# A class must cover this share of the labelled pixels to be named in a whole-frame caption;
# smaller regions are not what a caption writer would mention.
MIN_CAPTION_SHARE = 0.01
# Classes a caption names as countable things (with colour / subtype) rather than as scenery.
THING_CLASSES = frozenset({"car", "animal", "pedestrian", "cone", "roadblock", "chair", "house", "pole"})
# Scenery that every road frame contains: naming it in every caption carries no information.
UBIQUITOUS = frozenset({"road", "sky"})
NUMBER_WORDS = {2: "two", 3: "three", 4: "four"}
IRREGULAR_PLURALS = {
    "person": "people",
    "deer": "deer",
    "sheep": "sheep",
    "man": "men",
    "woman": "women",
    "child": "children",
    "moose": "moose",
    "bison": "bison",
}


@dataclass(frozen=True)
class ObjectFact:
    """One object instance in a frame."""

    kind: str  # a DriveWorld class name
    subtype: str | None = None  # e.g. "deer", "pickup truck"
    colour: str | None = None  # a colour name, e.g. "red"
    area: int = 0  # visible pixels


@dataclass(frozen=True)
class FrameFacts:
    """Everything a caption may say about one frame."""

    class_areas: dict[str, int]  # labelled pixels per class name (classes absent from the frame omitted)
    objects: tuple[ObjectFact, ...] = ()
    attributes: dict[str, str] = field(default_factory=dict)  # scene/season/weather/time -> value


def class_areas(labels: np.ndarray, classes: tuple[str, ...], ignore: int = 255) -> dict[str, int]:
    """Pixel count per class present in an (H, W) label map."""
    if labels.ndim != 2:
        raise ValueError(f"labels must be an (H, W) label map, got shape {labels.shape}")
    counts = np.bincount(labels[labels != ignore].ravel(), minlength=len(classes))
    if len(counts) > len(classes):
        raise ValueError(f"labels contain ids >= {len(classes)} (classes has {len(classes)} names)")
    return {name: int(n) for name, n in zip(classes, counts, strict=True) if n > 0}


def object_phrase(obj: ObjectFact, rng: random.Random, with_colour: float = 0.6) -> str:
    """'red pickup truck', 'deer', 'traffic cone' ... (no article)."""
    use_subtype = obj.subtype is not None and rng.random() < 0.7
    noun = obj.subtype if use_subtype else rng.choice(CLASS_PHRASES[obj.kind][:2])
    if obj.colour and rng.random() < with_colour:
        return f"{obj.colour} {noun}"
    return noun


def _list_phrase(items: list[str]) -> str:
    if len(items) == 1:
        return items[0]
    return ", ".join(items[:-1]) + " and " + items[-1]


def _counted(phrase: str, n: int) -> str:
    if n == 1:
        art = article(phrase)
        return f"{art} {phrase}" if art else phrase
    word = NUMBER_WORDS.get(n, "several")
    *front, last = phrase.split()
    return " ".join([word, *front, plural(last)])


def plural(noun: str) -> str:
    """English plural of one noun, covering the irregular ones world subtypes use."""
    if noun in IRREGULAR_PLURALS:
        return IRREGULAR_PLURALS[noun]
    if noun.endswith(("s", "sh", "ch", "x")):
        return noun + "es"
    if noun.endswith("y") and noun[-2:-1] not in tuple("aeiou"):
        return noun[:-1] + "ies"
    return noun + "s"


class CaptionGenerator:
    """Samples captions for frames, objects and single classes."""

    def __init__(self, rng: random.Random, max_objects: int = 4) -> None:
        if max_objects < 1:
            raise ValueError(f"max_objects must be >= 1, got {max_objects}")
        self.rng = rng
        self.max_objects = max_objects

    def mentionable(self, facts: FrameFacts) -> list[str]:
        """Noun phrases for what the frame shows, biggest first (things before scenery on ties)."""
        total = sum(facts.class_areas.values())
        if total == 0:
            return []
        phrases: list[tuple[float, str]] = []
        by_phrase: dict[str, list[ObjectFact]] = {}
        for obj in facts.objects:
            if obj.area / total >= MIN_CAPTION_SHARE / 4:  # objects are worth naming when small too
                by_phrase.setdefault(object_phrase(obj, self.rng), []).append(obj)
        for phrase, objs in by_phrase.items():
            phrases.append((sum(o.area for o in objs) / total + 1.0, _counted(phrase, len(objs))))
        named = {o.kind for o in facts.objects}
        for name, area in facts.class_areas.items():
            share = area / total
            if name in named or share < MIN_CAPTION_SHARE:
                continue
            if name in UBIQUITOUS and self.rng.random() < 0.7:
                continue
            phrase = self.rng.choice(CLASS_PHRASES[name])
            phrases.append((share, _counted(phrase, 1) if name in THING_CLASSES else phrase))
        phrases.sort(key=lambda p: -p[0])
        return [p for _, p in phrases]

    def frame_caption(self, facts: FrameFacts) -> str:
        """A whole-frame caption: scene attributes plus up to `max_objects` named contents."""
        rng = self.rng
        attrs = [(k, v) for k, v in facts.attributes.items() if k in ATTRIBUTE_PHRASES and rng.random() < 0.8]
        rng.shuffle(attrs)
        scene = facts.attributes.get("scene") if ("scene", facts.attributes.get("scene")) in attrs else None
        if scene is None:
            head = rng.choice(("a road", "a driving scene", "a view from a car", "a photo of a road"))
        else:
            head = rng.choice(ATTRIBUTE_PHRASES["scene"][scene])
        parts = [head] + [rng.choice(ATTRIBUTE_PHRASES[n][v]) for n, v in attrs if n != "scene"]
        caption = ", ".join(parts)
        contents = self.mentionable(facts)
        if contents:
            k = min(len(contents), rng.randint(1, self.max_objects))
            chosen = contents[:k] if rng.random() < 0.6 else rng.sample(contents, k)
            caption += rng.choice((" with ", ", showing ", "; there is ")) + _list_phrase(chosen)
        return caption

    def object_caption(self, obj: ObjectFact) -> str:
        """A caption for one object (crop or region): 'a photo of a red pickup truck'."""
        return fill(self.rng.choice(CONCEPT_TEMPLATES), object_phrase(obj, self.rng, with_colour=0.8))

    def class_caption(self, name: str) -> str:
        """A phrase for one class, e.g. a dense-target text: 'a photo of a traffic cone'."""
        if name not in CLASS_PHRASES:
            raise ValueError(f"name must be one of {sorted(CLASS_PHRASES)}, got {name!r}")
        return fill(self.rng.choice(CONCEPT_TEMPLATES), self.rng.choice(CLASS_PHRASES[name]))
