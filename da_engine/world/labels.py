"""Semantic label ids of DriveWorld frames (the class list is documented in `da_engine.world`)."""

from __future__ import annotations

CLASSES: tuple[str, ...] = (
    "sky",
    "road",
    "lane_marking",
    "shoulder",
    "grass",
    "field",
    "snow",
    "tree",
    "bush",
    "fence",
    "building",
    "sidewalk",
    "pole",
    "car",
    "animal",
    "pedestrian",
    "cone",
    "roadblock",
    "chair",
    "house",
)
CLASS_ID: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}
# The classes in plain words, as a text encoder (or an LLM asked for the concepts of a driving scene)
# spells them: ids that are not plain words, or are ambiguous alone, get their wording here.
_WORDING = {
    "lane_marking": "lane marking",
    "shoulder": "gravel shoulder",
    "field": "crop field",
    "cone": "traffic cone",
}
CLASS_WORDS: tuple[str, ...] = tuple(_WORDING.get(name, name) for name in CLASSES)
# The words a driving scene is described in: the classes plus "dark" (a night frame's unlit pixels
# match no class word well). The paper's cross-modal and augmentation experiments use this bank.
SCENE_CONCEPTS: tuple[str, ...] = (*CLASS_WORDS, "dark")
UNLABELLED = 255  # never drawn by the renderer; kept for datasets that mark ignored pixels

# Display colours of the classes (Cityscapes-like where a Cityscapes class exists), for overlays.
LABEL_COLOURS: tuple[tuple[int, int, int], ...] = (
    (70, 130, 180),  # sky
    (128, 64, 128),  # road
    (255, 255, 255),  # lane_marking
    (160, 120, 90),  # shoulder
    (107, 142, 35),  # grass
    (210, 190, 60),  # field
    (200, 230, 255),  # snow
    (0, 90, 0),  # tree
    (60, 170, 60),  # bush
    (190, 153, 153),  # fence
    (70, 70, 70),  # building
    (244, 35, 232),  # sidewalk
    (153, 153, 153),  # pole
    (0, 0, 142),  # car
    (255, 0, 0),  # animal
    (220, 20, 60),  # pedestrian
    (255, 140, 0),  # cone
    (255, 255, 0),  # roadblock
    (0, 255, 255),  # chair
    (255, 0, 255),  # house
)
