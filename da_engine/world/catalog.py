"""What can stand in a DriveWorld scene: object types with sizes, sprites and named colours.

Every instance draws a subtype and a colour name from here, so frames come with captions such as
"a red pickup truck" or "an orange maple" that match what was drawn. Car types are split into the
training set and the held-out set of the paper's OOD rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from da_engine.world import sprites as sp
from da_engine.world.labels import CLASS_ID

SPRITE_SIZE = 64

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (185, 32, 36),
    "dark red": (115, 22, 26),
    "blue": (38, 78, 172),
    "dark blue": (26, 36, 92),
    "light blue": (120, 170, 215),
    "white": (232, 232, 230),
    "black": (28, 28, 30),
    "silver": (172, 176, 182),
    "grey": (118, 120, 124),
    "dark grey": (58, 60, 64),
    "green": (46, 128, 52),
    "dark green": (26, 78, 36),
    "light green": (118, 182, 64),
    "olive": (98, 112, 44),
    "pink": (226, 150, 176),
    "yellow": (226, 196, 44),
    "golden": (214, 160, 40),
    "orange": (226, 112, 24),
    "brown": (108, 74, 46),
    "dark brown": (66, 44, 30),
    "tan": (186, 146, 98),
    "beige": (206, 190, 156),
    "cream": (232, 222, 196),
    "purple": (104, 58, 132),
    "red brick": (148, 66, 50),
    "blue glass": (72, 110, 140),
    "skin": (224, 178, 140),
    "black and white": (30, 30, 30),  # primary of a patched coat; its patches are the secondary white
}
COLOUR_NAMES: tuple[str, ...] = tuple(COLOURS)
COLOUR_ID: dict[str, int] = {name: i for i, name in enumerate(COLOUR_NAMES)}

# Seasonal foliage: a type whose primary colour is FOLIAGE picks from these by season.
FOLIAGE = "foliage"
FOLIAGE_COLOURS: dict[str, tuple[str, ...]] = {
    "spring": ("light green", "light green", "green", "pink"),
    "summer": ("green", "dark green", "olive"),
    "fall": ("orange", "red", "yellow", "golden", "brown"),
    "winter": ("brown", "dark brown"),  # bare deciduous trees: the colour of their branches
}
EVERGREEN_COLOURS: tuple[str, ...] = ("dark green", "green")


@dataclass(frozen=True)
class PropType:
    """A billboard object type. Sizes are metres: width across the view, height, depth along the road."""

    kind: str  # class name in CLASSES
    subtype: str
    painter: sp.Painter
    width: tuple[float, float]
    height: tuple[float, float]
    depth: tuple[float, float] = (0.5, 0.5)
    colours: dict[int, tuple[str, ...]] = field(default_factory=dict)  # role -> colour names to draw from
    variants: int = 1  # distinct random shapes
    seasonal: bool = False  # has winter variants (bare branches, snow caps)
    evergreen: bool = False


def _veg(
    subtype: str,
    painter: sp.Painter,
    kind: str,
    w: tuple[float, float],
    h: tuple[float, float],
    *,
    evergreen: bool = False,
    trunk: tuple[str, ...] = ("brown", "dark brown"),
) -> PropType:
    primary = EVERGREEN_COLOURS if evergreen else (FOLIAGE,)
    return PropType(
        kind,
        subtype,
        painter,
        w,
        h,
        colours={sp.PRIMARY: primary, sp.SECONDARY: trunk, sp.ACCENT: ("white",), sp.DARK: ("black",)},
        variants=3,
        seasonal=True,
        evergreen=evergreen,
    )


_CAR_PAINT = ("red", "blue", "white", "black", "silver", "grey", "green", "yellow", "dark blue", "orange")


def _car(subtype: str, painter: sp.Painter, w: float, h: float, length: float) -> PropType:
    return PropType(
        "car",
        subtype,
        painter,
        (w * 0.96, w * 1.04),
        (h * 0.96, h * 1.04),
        (length, length * 1.05),
        colours={
            sp.PRIMARY: _CAR_PAINT,
            sp.SECONDARY: ("dark grey",),
            sp.DARK: ("black",),
            sp.LIGHT: ("red",),
            sp.ACCENT: ("white",),
        },
    )


def _animal(
    subtype: str,
    painter: sp.Painter,
    w: tuple[float, float],
    h: tuple[float, float],
    coats: tuple[str, ...],
    second: tuple[str, ...],
    antlers: tuple[str, ...] = ("tan",),
) -> PropType:
    return PropType(
        "animal",
        subtype,
        painter,
        w,
        h,
        (0.5, 0.8),
        colours={
            sp.PRIMARY: coats,
            sp.SECONDARY: second,
            sp.DARK: ("black",),
            sp.ACCENT: ("white",),
            sp.TERTIARY: antlers,
        },
    )


PROP_TYPES: tuple[PropType, ...] = (
    _veg("oak", sp.paint_round_tree, "tree", (4.0, 7.0), (6.0, 10.0)),
    _veg("maple", sp.paint_broad_tree, "tree", (4.5, 7.5), (5.5, 9.0)),
    _veg("birch", sp.paint_birch, "tree", (2.5, 4.0), (7.0, 11.0), trunk=("white",)),
    _veg("poplar", sp.paint_poplar, "tree", (2.0, 3.0), (10.0, 15.0)),
    _veg("pine", sp.paint_pine, "tree", (3.5, 5.5), (8.0, 13.0), evergreen=True),
    _veg("spruce", sp.paint_spruce, "tree", (2.5, 4.0), (6.0, 11.0), evergreen=True),
    _veg("round bush", sp.paint_bush, "bush", (1.2, 2.6), (0.8, 1.6)),
    _veg("hedge", sp.paint_hedge, "bush", (2.5, 5.0), (0.9, 1.5)),
    PropType(
        "pole",
        "utility pole",
        sp.paint_utility_pole,
        (1.4, 1.8),
        (8.0, 10.0),
        colours={sp.PRIMARY: ("brown",), sp.ACCENT: ("white",)},
    ),
    PropType(
        "pole",
        "street lamp",
        sp.paint_street_lamp,
        (1.6, 2.0),
        (6.5, 8.0),
        colours={sp.PRIMARY: ("grey", "dark grey"), sp.LIGHT: ("cream",)},
    ),
    _car("sedan", sp.paint_sedan, 1.80, 1.45, 4.6),
    _car("hatchback", sp.paint_hatchback, 1.75, 1.50, 4.0),
    _car("suv", sp.paint_suv, 1.90, 1.75, 4.7),
    _car("van", sp.paint_van, 2.00, 2.20, 5.0),
    _car("pickup truck", sp.paint_pickup, 2.00, 1.85, 5.4),
    _car("sports car", sp.paint_sports_car, 1.95, 1.20, 4.4),
    _car("minibus", sp.paint_minibus, 2.10, 2.60, 6.0),
    _car("jeep", sp.paint_jeep, 1.85, 1.90, 4.2),
    _animal("deer", sp.paint_deer, (1.5, 1.8), (1.5, 1.8), ("brown", "tan"), ("tan",), ("tan", "dark brown")),
    _animal("cow", sp.paint_cow, (2.1, 2.5), (1.4, 1.6), ("black and white", "brown"), ("white",)),
    _animal("dog", sp.paint_dog, (0.8, 1.1), (0.6, 0.8), ("tan", "black", "brown", "white"), ("dark brown",)),
    _animal(
        "horse", sp.paint_horse, (2.0, 2.4), (1.7, 1.9), ("brown", "dark brown", "white", "black"), ("black",)
    ),
    _animal("moose", sp.paint_moose, (2.4, 2.9), (2.0, 2.3), ("dark brown",), ("brown",), ("tan",)),
    _animal("sheep", sp.paint_sheep, (1.1, 1.4), (0.8, 1.0), ("cream", "white"), ("black",)),
    PropType(
        "pedestrian",
        "standing person",
        sp.paint_pedestrian_standing,
        (0.55, 0.7),
        (1.6, 1.9),
        (0.4, 0.5),
        colours={
            sp.PRIMARY: ("red", "blue", "green", "yellow", "white", "black", "orange", "purple"),
            sp.SECONDARY: ("dark blue", "black", "grey", "brown"),
            sp.DARK: ("black",),
            sp.TERTIARY: ("skin",),
        },
    ),
    PropType(
        "pedestrian",
        "walking person",
        sp.paint_pedestrian_walking,
        (0.6, 0.8),
        (1.6, 1.9),
        (0.5, 0.6),
        colours={
            sp.PRIMARY: ("red", "blue", "green", "yellow", "white", "black", "orange", "purple"),
            sp.SECONDARY: ("dark blue", "black", "grey", "brown"),
            sp.DARK: ("black",),
            sp.TERTIARY: ("skin",),
        },
    ),
    PropType(
        "cone",
        "traffic cone",
        sp.paint_cone,
        (0.4, 0.5),
        (0.7, 0.9),
        (0.4, 0.5),
        colours={sp.PRIMARY: ("orange",), sp.ACCENT: ("white",), sp.DARK: ("black",)},
    ),
    PropType(
        "roadblock",
        "striped barrier",
        sp.paint_barrier_board,
        (1.8, 2.4),
        (1.0, 1.2),
        (0.6, 0.8),
        colours={sp.PRIMARY: ("red",), sp.ACCENT: ("white",), sp.SECONDARY: ("grey", "white")},
    ),
    PropType(
        "roadblock",
        "water barrier",
        sp.paint_jersey_barrier,
        (1.8, 2.2),
        (0.8, 1.0),
        (0.6, 0.7),
        colours={sp.PRIMARY: ("orange", "red", "white"), sp.ACCENT: ("white",)},
    ),
    PropType(
        "chair",
        "wooden chair",
        sp.paint_chair,
        (0.5, 0.6),
        (0.85, 1.0),
        (0.5, 0.6),
        colours={sp.PRIMARY: ("brown", "tan", "dark brown"), sp.SECONDARY: ("dark brown",)},
    ),
    PropType(
        "chair",
        "plastic chair",
        sp.paint_chair,
        (0.5, 0.6),
        (0.8, 0.9),
        (0.5, 0.6),
        colours={sp.PRIMARY: ("white", "blue", "red", "green"), sp.SECONDARY: ("grey",)},
    ),
    PropType(
        "house",
        "toy house",
        sp.paint_toy_house,
        (1.3, 1.8),
        (1.3, 1.8),
        (1.2, 1.6),
        colours={
            sp.PRIMARY: ("yellow", "white", "light blue", "pink", "cream"),
            sp.SECONDARY: ("brown", "red"),
            sp.DARK: ("dark blue",),
            sp.TERTIARY: ("red", "brown", "grey"),
            sp.ACCENT: ("white",),
        },
    ),
)
PROP_INDEX: dict[str, int] = {t.subtype: i for i, t in enumerate(PROP_TYPES)}


def subtypes(kind: str) -> tuple[str, ...]:
    return tuple(t.subtype for t in PROP_TYPES if t.kind == kind)


CAR_TYPES: dict[str, tuple[str, ...]] = {
    "train": ("sedan", "hatchback", "suv", "van"),
    "heldout": ("pickup truck", "sports car", "minibus", "jeep"),
}
ANIMAL_TYPES: tuple[str, ...] = subtypes("animal")
TREE_TYPES: tuple[str, ...] = subtypes("tree")
BUSH_TYPES: tuple[str, ...] = subtypes("bush")
# The obstacle subtypes each actor factor draws from (cars depend on the scenario's car set).
ACTOR_TYPES: dict[str, tuple[str, ...]] = {
    "animal": ANIMAL_TYPES,
    "pedestrian": subtypes("pedestrian"),
    "roadblock": subtypes("roadblock"),
    "cone": subtypes("cone"),
    "chair": subtypes("chair"),
    "house": subtypes("house"),
}


@dataclass(frozen=True)
class WallType:
    """A wall along the road side: a building facade or a fence, drawn by ray casting (see render.py)."""

    kind: str  # "building" or "fence"
    subtype: str
    colours: tuple[str, ...]
    height: tuple[float, float]
    style: int  # texture: 0 brick/plaster windows, 1 glass curtain wall, 2 rail fence, 3 picket fence


WALL_TYPES: tuple[WallType, ...] = (
    WallType("building", "brick building", ("red brick", "brown", "dark red"), (7.0, 16.0), 0),
    WallType("building", "concrete building", ("grey", "beige", "white", "cream"), (9.0, 24.0), 0),
    WallType("building", "painted house", ("yellow", "light blue", "pink", "cream"), (6.0, 10.0), 0),
    WallType("building", "glass office", ("blue glass",), (15.0, 30.0), 1),
    WallType("fence", "wooden fence", ("brown", "tan"), (1.1, 1.4), 2),
    WallType("fence", "metal fence", ("grey", "silver"), (1.0, 1.3), 2),
    WallType("fence", "picket fence", ("white",), (0.9, 1.1), 3),
)
WALL_INDEX: dict[str, int] = {t.subtype: i for i, t in enumerate(WALL_TYPES)}
BUILDING_TYPES = tuple(i for i, t in enumerate(WALL_TYPES) if t.kind == "building")
FENCE_TYPES = tuple(i for i, t in enumerate(WALL_TYPES) if t.kind == "fence")


@dataclass(frozen=True)
class SpriteAtlas:
    """All sprite variants stacked: role (S, T, T) uint8 (255 = transparent), shade (S, T, T) float32."""

    role: np.ndarray
    shade: np.ndarray
    label: np.ndarray  # (S,) class id of each sprite
    first: np.ndarray  # (num prop types, 2) index of variant 0 for [summer look, winter look]


@cache
def sprite_atlas() -> SpriteAtlas:
    """Paint every variant once (deterministic: variant seeds are fixed)."""
    roles, shades, labels = [], [], []
    first = np.zeros((len(PROP_TYPES), 2), dtype=np.int64)
    for t_index, ptype in enumerate(PROP_TYPES):
        for winter in (False, True):
            if winter and not ptype.seasonal:
                first[t_index, 1] = first[t_index, 0]
                continue
            first[t_index, int(winter)] = len(roles)
            for v in range(ptype.variants):
                role, shade = sp.render_sprite(
                    ptype.painter, SPRITE_SIZE, seed=1000 * t_index + v, winter=winter
                )
                roles.append(role)
                shades.append(shade)
                labels.append(CLASS_ID[ptype.kind])
    return SpriteAtlas(np.stack(roles), np.stack(shades), np.asarray(labels, dtype=np.int64), first)


def colour_table() -> np.ndarray:
    """(num colours, 3) float32 RGB in [0, 1], indexed by COLOUR_ID."""
    return np.asarray([COLOURS[n] for n in COLOUR_NAMES], dtype=np.float32) / 255.0
