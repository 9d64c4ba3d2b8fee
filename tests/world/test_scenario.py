from __future__ import annotations

import itertools

import pytest

from da_engine.world import (
    ACTORS,
    CAR_SETS,
    ID_SCENARIO,
    PAPER_SCENARIOS,
    REAL_CAR_SCENARIOS,
    SCENES,
    SEASONS,
    TIMES,
    WEATHERS,
    Scenario,
    as_scenario,
    paper_label,
)


def test_codes_round_trip_and_are_unique() -> None:
    combos = list(itertools.product(SCENES, SEASONS, WEATHERS, TIMES, ACTORS, CAR_SETS))
    codes = set()
    for combo in combos:
        sc = Scenario(*combo)
        assert Scenario.from_code(sc.code) == sc
        codes.add(sc.code)
    assert len(codes) == len(combos)
    assert ID_SCENARIO.code == "rural-summer-dry-day-car"
    assert Scenario("rural", "spring", cars="heldout").code == "rural-spring-dry-day-car-heldout_cars"


def test_paper_rows() -> None:
    labels = list(PAPER_SCENARIOS)
    assert len(labels) == 15 and labels[0] == "ID" and PAPER_SCENARIOS["ID"] == ID_SCENARIO
    rows = list(PAPER_SCENARIOS.values())
    assert sum(sc.scene == "rural" for sc in rows[1:]) == 8
    assert sum(sc.scene == "urban" for sc in rows[1:]) == 6
    assert len(set(rows)) == 15
    # Every OOD car row uses held-out car types (the paper's dagger); the ID row uses training cars.
    assert all(sc.cars == "heldout" for sc in rows[1:] if sc.actor == "car")
    assert ID_SCENARIO.cars == "train"
    # Spring and summer no longer collide: RSDDC is spring, ID is summer.
    assert PAPER_SCENARIOS["RSDDC"].season == "spring" and ID_SCENARIO.season == "summer"
    assert PAPER_SCENARIOS["RWSDA"] == Scenario("rural", "winter", "snow", "day", "animal")
    assert PAPER_SCENARIOS["USRDC"] == Scenario("urban", "summer", "rain", "day", "car", cars="heldout")
    for label, sc in PAPER_SCENARIOS.items():
        assert paper_label(sc) == label
        assert as_scenario(label) == sc
    assert paper_label(Scenario("urban", "winter")) is None


def test_real_car_obstacles() -> None:
    assert list(REAL_CAR_SCENARIOS) == ["Pedestrian", "Roadblock", "Cone", "Chair", "House"]
    assert all(sc.scene == "rural" and sc.season == "summer" for sc in REAL_CAR_SCENARIOS.values())


@pytest.mark.parametrize(
    ("code", "field"),
    [
        ("rural-sumer-dry-day-car", "season"),
        ("city-summer-dry-day-car", "scene"),
        ("rural-summer-fog-day-car", "weather"),
        ("rural-summer-dry-dusk-car", "time"),
        ("rural-summer-dry-day-truck", "actor"),
        ("rural-summer-dry-day-car-newcars", "heldout_cars"),
        ("rural-summer-dry", "scene-season-weather-time-actor"),
        ("RSDDC", "ambiguous"),
    ],
)
def test_bad_codes_name_the_field(code: str, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        Scenario.from_code(code)


def test_bad_factors_name_the_field() -> None:
    with pytest.raises(ValueError, match="Scenario.weather"):
        Scenario(weather="hail")
    with pytest.raises(ValueError, match="unknown scenario factor"):
        ID_SCENARIO.replace(colour="red")
    with pytest.raises(ValueError, match="str"):
        Scenario.from_code(3)  # type: ignore[arg-type]
