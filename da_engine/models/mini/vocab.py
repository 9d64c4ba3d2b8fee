"""Words the built-in model is trained on: class phrases, scenario attributes, templates, held-out words.

Training phrases are deliberately varied (synonyms, plurals, short descriptions) so the image tower
learns to land near *meanings* in MiniLM space, not near 20 fixed strings. The open-vocabulary test
words in `heldout_words.json` were fixed before training and must never reach a training caption;
`check_no_heldout` enforces that on every caption set.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from functools import cache
from pathlib import Path

# Phrases per DriveWorld class (keys follow da_engine.world.CLASSES). The first phrase is the plain
# name used by default prompts and the benchmark; the rest are training-time variants.
CLASS_PHRASES: dict[str, tuple[str, ...]] = {
    "sky": ("sky", "the sky", "open sky", "sky above the horizon"),
    "road": ("road", "street", "asphalt road", "roadway", "paved road", "driving lane"),
    "lane_marking": ("lane marking", "lane line", "painted road line", "road marking", "white line"),
    "shoulder": ("road shoulder", "shoulder of the road", "edge of the road", "gravel shoulder"),
    "grass": ("grass", "grassy ground", "green grass", "patch of grass"),
    "field": ("field", "farm field", "crop field", "open field", "agricultural field"),
    "snow": ("snow", "snow on the ground", "snowy ground", "snow cover"),
    "tree": ("tree", "trees", "forest", "tall tree", "woods at the road"),
    "bush": ("bush", "bushes", "shrub", "small bush"),
    "fence": ("fence", "wooden fence", "fence along the road", "fence posts"),
    "building": ("building", "office building", "apartment building", "city building", "storefront"),
    "sidewalk": ("sidewalk", "walkway", "paved sidewalk", "sidewalk next to the street"),
    "pole": ("pole", "street light", "utility pole", "light pole", "sign pole"),
    "car": ("car", "vehicle", "passenger car", "motor vehicle"),
    "animal": ("animal", "animal on the road", "large animal"),
    "pedestrian": ("pedestrian", "person", "person walking", "man walking", "people"),
    "cone": ("traffic cone", "cone", "orange cone", "safety cone"),
    "roadblock": ("roadblock", "road barrier", "road closure barrier", "blocked road"),
    "chair": ("chair", "camping chair", "folding chair", "chair on the road"),
    "house": ("house", "small house", "little house", "house on the road", "miniature house"),
}

# Scenario attributes (values follow da_engine.world's Scenario fields) -> caption phrases. A scene
# phrase opens a caption; the others follow it. The first phrase per value is the canonical one.
ATTRIBUTE_PHRASES: dict[str, dict[str, tuple[str, ...]]] = {
    "scene": {
        "rural": (
            "a rural road",
            "a country road",
            "a road through the countryside",
            "a rural driving scene",
        ),
        "urban": ("an urban street", "a city street", "a road in the city", "an urban driving scene"),
    },
    "season": {
        "spring": ("in spring", "in springtime", "spring season"),
        "summer": ("in summer", "in summertime", "summer season"),
        "fall": ("in fall", "in autumn", "autumn season", "fall season"),
        "winter": ("in winter", "in wintertime", "winter season"),
    },
    "weather": {
        "dry": ("dry weather", "clear weather", "on a dry road"),
        "rain": ("in the rain", "rainy weather", "wet road in the rain"),
        "snow": ("snowy weather", "while it is snowing", "in falling snow"),
    },
    "time": {
        "day": ("during the day", "in daylight", "daytime"),
        "night": ("at night", "in the dark", "nighttime"),
    },
}

# Caption openings that carry no attribute, for prompts that name a single one.
NEUTRAL_HEADS: tuple[str, ...] = ("a road", "a driving scene", "a photo of a road", "a view from a car")

# Templates for single concepts (crops, patch targets). "{}" is the concept phrase.
# The last two are the product's own default prompts (da_engine.models.text), kept verbatim.
CONCEPT_TEMPLATES: tuple[str, ...] = (
    "{}",
    "a photo of {a} {}",
    "{a} {} in a driving scene",
    "a close-up of {a} {}",
    "there is {a} {} here",
    "a photo of a {}.",
    "a photo of a {} on the road.",
)

HELDOUT_FILE = Path(__file__).with_name("heldout_words.json")


def attribute_prompts(name: str, value: str) -> list[str]:
    """Every prompt that states one attribute value alone, e.g. ('time', 'night') -> 'a road, at night'."""
    phrases = ATTRIBUTE_PHRASES[name][value]
    if name == "scene":
        return [*phrases, *(f"a photo of {p}" for p in phrases)]
    return [f"{head}, {p}" for head in NEUTRAL_HEADS for p in phrases]


@cache
def heldout_words() -> dict[str, str]:
    """Open-vocabulary test words -> the class each should match (fixed before training)."""
    return dict(json.loads(HELDOUT_FILE.read_text())["words"])


# Phrases (from CLASS_PHRASES) that are plural or mass nouns and so take no indefinite article.
NO_ARTICLE = frozenset(
    {
        "grass",
        "green grass",
        "grassy ground",
        "snow",
        "snow on the ground",
        "snowy ground",
        "snow cover",
        "trees",
        "woods at the road",
        "bushes",
        "fence posts",
        "people",
        "sky",
        "open sky",
        "sky above the horizon",
    }
)


def article(phrase: str) -> str:
    """English indefinite article for a phrase ('' for plural and mass nouns)."""
    if phrase in NO_ARTICLE or phrase.startswith("the "):
        return ""
    return "an" if phrase[0].lower() in "aeiou" else "a"


def fill(template: str, phrase: str) -> str:
    """Fill a concept template, dropping the article slot where the phrase takes none."""
    art = article(phrase)
    text = template.replace("{a} ", f"{art} " if art else "").replace("{}", phrase)
    return re.sub(r"\s+", " ", text).strip()


@cache
def _heldout_pattern() -> re.Pattern[str]:
    words = sorted(heldout_words(), key=len, reverse=True)
    return re.compile(r"\b(" + "|".join(re.escape(w) for w in words) + r")\b", re.IGNORECASE)


def check_no_heldout(texts: Iterable[str]) -> None:
    """Raise if any training text contains an open-vocabulary test word (that would leak the test)."""
    pattern = _heldout_pattern()
    for text in texts:
        match = pattern.search(text)
        if match:
            raise ValueError(f"training text {text!r} contains the held-out test word {match.group(0)!r}")
