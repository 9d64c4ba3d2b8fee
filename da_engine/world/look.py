"""How a scenario looks: colours of the ground and sky, light, haze and weather effects.

Each factor has one visible signature a person would name: foliage and field colour by season,
snow-covered ground in winter, rain as grey sky, streaks, a darker wet road and lower contrast,
snowfall, and at night a dark sky, low ambient light and the ego car's headlight cone.
Per-environment jitter keeps two frames of one scenario from looking identical.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from da_engine.world.batching import Batched
from da_engine.world.labels import CLASS_ID, CLASSES
from da_engine.world.scenario import Scenario


def _rgb(*values: int) -> np.ndarray:
    return np.asarray(values, dtype=np.float32) / 255.0


# Ground colours by season (rural); winter turns grass and fields into snow (see layout.ground classes).
_GRASS = {
    "spring": _rgb(104, 168, 64),
    "summer": _rgb(78, 132, 48),
    "fall": _rgb(128, 122, 60),
    "winter": _rgb(120, 112, 84),
}
_FIELD = {
    "spring": _rgb(118, 160, 72),
    "summer": _rgb(196, 170, 86),
    "fall": _rgb(118, 86, 56),
    "winter": _rgb(110, 96, 80),
}
_SKY_DAY = {
    "spring": (_rgb(82, 140, 214), _rgb(178, 206, 236)),
    "summer": (_rgb(58, 122, 210), _rgb(166, 200, 238)),
    "fall": (_rgb(104, 142, 196), _rgb(202, 204, 212)),
    "winter": (_rgb(146, 168, 200), _rgb(214, 220, 230)),
}


@dataclass
class Look(Batched):
    """Rendering constants of one environment (colours float32 RGB in [0, 1]).

    `scenario_look` returns one environment's look with plain floats; `World.look` holds the batch, every
    field with a leading environment axis.
    """

    palette: np.ndarray  # (num classes, 3) colour of ground/"stuff" classes
    texture: np.ndarray  # (num classes,) amplitude of the ground noise texture
    sky_top: np.ndarray  # (3,)
    sky_horizon: np.ndarray  # (3,)
    haze: np.ndarray  # (3,) colour distant things fade into
    visibility_m: float | np.ndarray  # distance at which haze reaches 63 %
    ambient: float | np.ndarray  # light multiplier away from headlights
    headlights: float | np.ndarray  # headlight intensity (0 by day)
    rain: float | np.ndarray  # streak density
    snowfall: float | np.ndarray  # flake density
    contrast: float | np.ndarray  # 1 = full contrast; rain lowers it
    stars: float | np.ndarray  # probability of a star per sky pixel (clear nights)
    lit_windows: float | np.ndarray  # fraction of building windows lit (night)
    horizon_colour: np.ndarray  # (3,) distant treeline or skyline


def scenario_look(sc: Scenario, rng: np.random.Generator) -> Look:
    """The look of one environment of scenario `sc`; `rng` adds small per-environment variation."""
    palette = np.full((len(CLASSES), 3), 0.5, dtype=np.float32)
    texture = np.zeros(len(CLASSES), dtype=np.float32)

    def jitter() -> np.ndarray:
        return rng.uniform(0.92, 1.08, 3).astype(np.float32)

    urban = sc.scene == "urban"
    road = _rgb(84, 84, 88) if urban else _rgb(98, 96, 94)
    palette[CLASS_ID["road"]] = road * rng.uniform(0.9, 1.1)
    palette[CLASS_ID["lane_marking"]] = _rgb(236, 236, 228)
    palette[CLASS_ID["shoulder"]] = _rgb(150, 138, 118) * jitter()
    palette[CLASS_ID["grass"]] = _GRASS[sc.season] * jitter()
    palette[CLASS_ID["field"]] = _FIELD[sc.season] * jitter()
    palette[CLASS_ID["snow"]] = _rgb(232, 236, 244) * rng.uniform(0.95, 1.0)
    palette[CLASS_ID["sidewalk"]] = _rgb(168, 162, 152) * jitter()
    texture[[CLASS_ID[n] for n in ("road", "shoulder", "grass", "field", "sidewalk", "snow")]] = (
        0.06,
        0.16,
        0.2,
        0.16,
        0.08,
        0.04,
    )

    sky_top, sky_horizon = (c * jitter() for c in _SKY_DAY[sc.season])
    haze = sky_horizon.copy()
    visibility, ambient, headlights, contrast = rng.uniform(450, 650), 1.0, 0.0, 1.0
    rain = snowfall = stars = lit_windows = 0.0

    if sc.season == "winter":
        palette[CLASS_ID["sidewalk"]] = _rgb(206, 208, 214)
        palette[CLASS_ID["road"]] *= 1.15
    if sc.weather == "rain":
        sky_top, sky_horizon = _rgb(112, 118, 128) * jitter(), _rgb(150, 154, 160)
        haze = sky_horizon.copy()
        palette[CLASS_ID["road"]] *= 0.55  # wet asphalt
        palette[CLASS_ID["shoulder"]] *= 0.75
        texture[CLASS_ID["road"]] = 0.12  # puddles
        visibility, contrast, rain = rng.uniform(110, 160), 0.72, rng.uniform(0.6, 1.0)
    elif sc.weather == "snow":
        sky_top, sky_horizon = _rgb(178, 184, 196) * jitter(), _rgb(214, 218, 226)
        haze = sky_horizon.copy()
        palette[CLASS_ID["road"]] = _rgb(150, 150, 156)  # packed snow on asphalt
        texture[CLASS_ID["road"]] = 0.14
        visibility, contrast, snowfall = rng.uniform(80, 130), 0.85, rng.uniform(0.6, 1.0)

    if sc.time == "night":
        sky_top = _rgb(6, 8, 22)
        sky_horizon = _rgb(40, 32, 34) if urban else _rgb(14, 18, 36)  # city glow on the horizon
        haze = sky_horizon.copy()
        ambient = 0.26 if urban else 0.1  # street lights
        headlights = 1.6
        stars = 0.0 if (urban or sc.weather != "dry") else 0.004
        lit_windows = 0.45 if urban else 0.0
        visibility = min(visibility, 220.0)

    horizon = (_rgb(120, 126, 140) if urban else palette[CLASS_ID["grass"]] * 0.55) * jitter()
    return Look(
        palette,
        texture,
        sky_top.astype(np.float32),
        sky_horizon.astype(np.float32),
        haze.astype(np.float32),
        float(visibility),
        float(ambient),
        float(headlights),
        float(rain),
        float(snowfall),
        float(contrast),
        float(stars),
        float(lit_windows),
        horizon.astype(np.float32),
    )
