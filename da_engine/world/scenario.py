"""Scenario factors, unambiguous scenario codes and the paper's scenario tables.

A scenario is one value per factor: scene, season, weather, time of day, actor (the kind of obstacle
placed in the ego lane) and the car set (training car types or the held-out types the paper marks
with a dagger). Its code spells every factor out, e.g. ``rural-summer-dry-day-car`` or
``urban-summer-rain-day-car-heldout_cars``; the paper's own codes use ``S`` for both spring and
summer, so they are only accepted as row labels of `PAPER_SCENARIOS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

SCENES: tuple[str, ...] = ("rural", "urban")
SEASONS: tuple[str, ...] = ("spring", "summer", "fall", "winter")
WEATHERS: tuple[str, ...] = ("dry", "rain", "snow")
TIMES: tuple[str, ...] = ("day", "night")
# car and animal are the paper's simulation actors; the rest are the obstacles of its real-car test.
ACTORS: tuple[str, ...] = ("car", "animal", "pedestrian", "roadblock", "cone", "chair", "house")
CAR_SETS: tuple[str, ...] = ("train", "heldout")

_FACTORS: dict[str, tuple[str, ...]] = {
    "scene": SCENES,
    "season": SEASONS,
    "weather": WEATHERS,
    "time": TIMES,
    "actor": ACTORS,
    "cars": CAR_SETS,
}
_HELDOUT_SUFFIX = "heldout_cars"


@dataclass(frozen=True)
class Scenario:
    """One combination of scenario factors; every field is validated against its accepted values."""

    scene: str = "rural"
    season: str = "summer"
    weather: str = "dry"
    time: str = "day"
    actor: str = "car"
    cars: str = "train"  # which car types appear (obstacle and parked cars): training or held-out types

    def __post_init__(self) -> None:
        for name, accepted in _FACTORS.items():
            value = getattr(self, name)
            if value not in accepted:
                raise ValueError(f"Scenario.{name} must be one of {accepted}, got {value!r}")

    @property
    def code(self) -> str:
        """Unambiguous, human-readable code; round-trips through `Scenario.from_code`."""
        parts = [self.scene, self.season, self.weather, self.time, self.actor]
        if self.cars == "heldout":
            parts.append(_HELDOUT_SUFFIX)
        return "-".join(parts)

    @classmethod
    def from_code(cls, code: str) -> Scenario:
        """Parse a code made by `.code` (``scene-season-weather-time-actor[-heldout_cars]``)."""
        if not isinstance(code, str):
            raise ValueError(f"scenario code must be a str, got {type(code).__name__}")
        if code in PAPER_SCENARIOS:
            raise ValueError(
                f"scenario code {code!r} is a paper row label (ambiguous: S is spring and summer); "
                f"use PAPER_SCENARIOS[{code!r}] or a code like {ID_SCENARIO.code!r}"
            )
        parts = code.strip().lower().split("-")
        if len(parts) not in (5, 6):
            raise ValueError(
                f"scenario code {code!r} must read scene-season-weather-time-actor[-{_HELDOUT_SUFFIX}], "
                f"e.g. {ID_SCENARIO.code!r}"
            )
        cars = "train"
        if len(parts) == 6:
            if parts[5] != _HELDOUT_SUFFIX:
                raise ValueError(
                    f"scenario code {code!r}: the optional last part must be {_HELDOUT_SUFFIX!r}, "
                    f"got {parts[5]!r}"
                )
            cars = "heldout"
        names = ("scene", "season", "weather", "time", "actor")
        for name, value in zip(names, parts, strict=False):
            if value not in _FACTORS[name]:
                raise ValueError(
                    f"scenario code {code!r}: {name} must be one of {_FACTORS[name]}, got {value!r}"
                )
        return cls(*parts[:5], cars=cars)

    def replace(self, **changes: str) -> Scenario:
        """A copy with some factors changed (validated like the constructor)."""
        unknown = set(changes) - set(_FACTORS)
        if unknown:
            raise ValueError(f"unknown scenario factor(s) {sorted(unknown)}; factors are {tuple(_FACTORS)}")
        values = {name: getattr(self, name) for name in _FACTORS} | changes
        return Scenario(**values)


def as_scenario(value: Scenario | str) -> Scenario:
    """Accept a `Scenario`, a scenario code or a paper row label."""
    if isinstance(value, Scenario):
        return value
    if isinstance(value, str) and value in PAPER_SCENARIOS:
        return PAPER_SCENARIOS[value]
    return Scenario.from_code(value)


def _row(scene: str, season: str, weather: str, time: str, actor: str) -> Scenario:
    # Every OOD car row of the paper uses car types different from training (its dagger).
    return Scenario(scene, season, weather, time, actor, cars="heldout" if actor == "car" else "train")


ID_SCENARIO = Scenario("rural", "summer", "dry", "day", "car")

# The 15 rows of the paper's OOD table, in its order, keyed by the paper's row label (the codes of its
# data-augmentation table; "ID" for the in-distribution row since RSDDC also names rural spring).
PAPER_SCENARIOS: Mapping[str, Scenario] = MappingProxyType(
    {
        "ID": ID_SCENARIO,
        "RSDDC": _row("rural", "spring", "dry", "day", "car"),
        "RSDNC": _row("rural", "summer", "dry", "night", "car"),
        "RFDDC": _row("rural", "fall", "dry", "day", "car"),
        "RWSDC": _row("rural", "winter", "snow", "day", "car"),
        "RSDDA": _row("rural", "spring", "dry", "day", "animal"),
        "RSDNA": _row("rural", "summer", "dry", "night", "animal"),
        "RFDDA": _row("rural", "fall", "dry", "day", "animal"),
        "RWSDA": _row("rural", "winter", "snow", "day", "animal"),
        "USDDC": _row("urban", "summer", "dry", "day", "car"),
        "USRDC": _row("urban", "summer", "rain", "day", "car"),
        "USDNC": _row("urban", "summer", "dry", "night", "car"),
        "USDDA": _row("urban", "summer", "dry", "day", "animal"),
        "USRDA": _row("urban", "summer", "rain", "day", "animal"),
        "USDNA": _row("urban", "summer", "dry", "night", "animal"),
    }
)
PAPER_ROW_GROUP: Mapping[str, str] = MappingProxyType(
    {label: "id" if label == "ID" else sc.scene for label, sc in PAPER_SCENARIOS.items()}
)


def ood_summary(by_row: Mapping[str, float]) -> dict[str, float | None]:
    """Scores keyed by paper row label -> ID, the mean over the OOD rows present, and the rural / urban
    OOD means (None when absent): how Table I sums up a method."""

    def mean(group: str | None) -> float | None:
        values = [v for row, v in by_row.items() if row != "ID" and group in (None, PAPER_ROW_GROUP[row])]
        return sum(values) / len(values) if values else None

    return {"ID": by_row.get("ID"), "OOD": mean(None), "rural": mean("rural"), "urban": mean("urban")}


# The obstacle-avoidance columns of the paper's real-car test (summer, rural test track, daytime).
REAL_CAR_SCENARIOS: Mapping[str, Scenario] = MappingProxyType(
    {kind.capitalize(): ID_SCENARIO.replace(actor=kind) for kind in ACTORS[2:]}
)


def paper_label(scenario: Scenario | str) -> str | None:
    """The paper's row label of a scenario, or None when the scenario is not one of its 15 rows."""
    sc = as_scenario(scenario)
    return next((label for label, row in PAPER_SCENARIOS.items() if row == sc), None)
