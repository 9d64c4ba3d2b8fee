"""Procedural worlds: road, ground cross-section, roadside objects, walls, backdrop and obstacles.

`build_world(scenarios, seeds)` makes one world per environment from its own seed, so a world depends
only on its scenario, its seed and the config (not on the rest of the batch).
Rural roads get gravel shoulders, grass, crop fields, fences, trees, bushes and utility poles; urban
streets get parking strips, sidewalks, building facades, street lamps, street trees and parked cars.
Obstacles (the scenario's actor) stand in the ego lane - the right lane - at random distances.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from da_engine.world import catalog as cat
from da_engine.world import sprites as sp
from da_engine.world.batching import Batched
from da_engine.world.labels import CLASS_ID
from da_engine.world.look import Look, scenario_look
from da_engine.world.road import Road, generate_road
from da_engine.world.scenario import Scenario

HORIZON_BINS = 1024  # angular resolution of the distant treeline / skyline
_LONG_OBSTACLE_M = 2.5  # obstacles at least this long are drawn with a front face too


@dataclass(frozen=True)
class WorldConfig:
    """How worlds are laid out; distances in metres along the road."""

    road_length_m: float = 650.0
    ds: float = 0.5
    start_s: float = 20.0  # where the ego starts
    obstacles: bool = True
    first_obstacle_m: tuple[float, float] = (35.0, 60.0)  # distance of the first obstacle past start_s
    obstacle_gap_m: tuple[float, float] = (70.0, 120.0)  # between obstacles (room to pass and recover)
    obstacle_lateral_m: float = 0.4  # obstacles stand up to this far from the lane centre

    def __post_init__(self) -> None:
        if not self.road_length_m >= 100.0:
            raise ValueError(f"road_length_m must be >= 100, got {self.road_length_m}")
        if not 0.05 <= self.ds <= 2.0:
            raise ValueError(f"ds must be in [0.05, 2.0] m, got {self.ds}")
        if not 0.0 <= self.start_s < self.road_length_m - 50.0:
            raise ValueError(f"start_s must be in [0, road_length_m - 50), got {self.start_s}")
        for name in ("first_obstacle_m", "obstacle_gap_m"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {(lo, hi)}")
        if not 0.0 <= self.obstacle_lateral_m <= 1.0:
            raise ValueError(f"obstacle_lateral_m must be in [0, 1], got {self.obstacle_lateral_m}")


@dataclass
class CrossSection(Batched):
    """Ground classes by lateral distance |d| from the centreline, per side (0 = left, 1 = right)."""

    bounds: np.ndarray  # (B, 2, 3) float32: class k covers bounds[k-1] <= |d| < bounds[k]
    classes: np.ndarray  # (B, 2, 4) int64 class ids
    wall_offset: np.ndarray  # (B, 2) float32 |d| of the wall line (inf: no walls on that side)


@dataclass
class Props(Batched):
    """Billboards (B, K): the obstacles first (slots 0..num obstacles-1, then the front faces of long
    obstacles), then trees, bushes, poles and parked cars."""

    RAGGED_AXIS = 1
    x: np.ndarray  # world position of the billboard's ground point
    y: np.ndarray
    width: np.ndarray  # metres
    height: np.ndarray
    sprite: np.ndarray  # atlas index, -1 = empty slot
    flip: np.ndarray  # mirror the sprite horizontally
    palette: np.ndarray  # (B, K, NUM_ROLES, 3) colour of each role
    glow: np.ndarray  # (B, K, NUM_ROLES) emissive roles (lamps, tail lights at night)
    ptype: np.ndarray  # index into catalog.PROP_TYPES, -1 = empty
    colour: np.ndarray  # COLOUR_ID of the primary colour (the instance's colour name)
    owner: np.ndarray  # slot of the object this billboard belongs to (its instance); -1 = empty


@dataclass
class Walls(Batched):
    """Wall segments (B, 2 sides, N) along the wall line of each side, sorted by s0 (empty slots at +inf)."""

    RAGGED_AXIS = 2
    PAD = {"s0": np.inf, "s1": np.inf}
    s0: np.ndarray
    s1: np.ndarray
    height: np.ndarray
    wtype: np.ndarray  # index into catalog.WALL_TYPES, -1 = empty slot
    colour: np.ndarray  # (B, 2, N, 3)
    colour_id: np.ndarray


@dataclass
class Obstacles(Batched):
    """Obstacles in the ego lane (B, NO): footprint centre (s, d), extents, and their billboard slot."""

    RAGGED_AXIS = 1
    s: np.ndarray
    d: np.ndarray
    length: np.ndarray  # along the road
    width: np.ndarray  # across the road
    prop: np.ndarray  # slot in Props, -1 = empty

    @property
    def valid(self) -> np.ndarray:
        return self.prop >= 0


@dataclass
class Backdrop(Batched):
    """Distant silhouette above the horizon, indexed by world bearing."""

    profile: np.ndarray  # (B, HORIZON_BINS) tangent of the silhouette's elevation angle
    label: np.ndarray  # (B,) class id (tree or building)
    colour: np.ndarray  # (B, 3)


@dataclass(eq=False)
class World:
    """The batched worlds of `len(scenarios)` environments."""

    scenarios: list[Scenario]
    seeds: list[int]
    road: Road
    cross: CrossSection
    look: Look
    props: Props
    walls: Walls
    obstacles: Obstacles
    backdrop: Backdrop
    # Derived per-env tables (the renderer's) and the version of each env they were made from: `assign`
    # bumps the versions of the envs it replaces, so a cache refreshes only those rows.
    cache: dict = field(default_factory=dict)
    versions: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        if self.versions.shape != (self.num_envs,):
            self.versions = np.zeros(self.num_envs, dtype=np.int64)

    @property
    def num_envs(self) -> int:
        return len(self.scenarios)

    def _parts(self) -> list[str]:
        skip = ("scenarios", "seeds", "cache", "versions")
        return [f.name for f in dataclasses.fields(self) if f.name not in skip]

    def assign(self, env: np.ndarray, other: World) -> None:
        """Replace environments `env` by the environments of `other`."""
        env = np.asarray(env)
        self.versions[env] += 1
        for name in self._parts():
            getattr(self, name).assign(env, getattr(other, name))
        for j, e in enumerate(env.tolist()):
            self.scenarios[e] = other.scenarios[j]
            self.seeds[e] = other.seeds[j]

    def select(self, env: np.ndarray) -> World:
        env = np.asarray(env)
        parts = {name: getattr(self, name).select(env) for name in self._parts()}
        return World(
            [self.scenarios[e] for e in env.tolist()], [self.seeds[e] for e in env.tolist()], **parts
        )


# --- per-environment generation ---------------------------------------------------------------------------


class _PropList:
    """Collects props in road coordinates while a world is generated."""

    def __init__(self) -> None:
        self.s: list[np.ndarray] = []
        self.d: list[np.ndarray] = []
        self.ptype: list[np.ndarray] = []
        self.scale: list[np.ndarray] = []

    def add(self, s: np.ndarray, d: np.ndarray, ptype: np.ndarray | int, scale: float = 1.0) -> None:
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        self.s.append(s)
        self.d.append(np.broadcast_to(np.asarray(d, dtype=np.float64), s.shape))
        self.ptype.append(np.broadcast_to(np.asarray(ptype, dtype=np.int64), s.shape))
        self.scale.append(np.full(s.shape, scale))

    def arrays(self) -> tuple[np.ndarray, ...]:
        if not self.s:
            return tuple(np.zeros(0) for _ in range(3)) + (np.zeros(0, dtype=np.int64),)
        return (
            np.concatenate(self.s),
            np.concatenate(self.d),
            np.concatenate(self.scale),
            np.concatenate(self.ptype),
        )


def _along(rng: np.random.Generator, start: float, end: float, mean_gap: float, min_gap: float) -> np.ndarray:
    """Positions of a renewal process along the road (gaps min_gap + exponential)."""
    count = int((end - start) / (min_gap + mean_gap) * 2) + 4
    s = start + np.cumsum(min_gap + rng.exponential(mean_gap, count))
    return s[s < end]


def _types(names: tuple[str, ...]) -> np.ndarray:
    return np.asarray([cat.PROP_INDEX[n] for n in names], dtype=np.int64)


def _pick(
    rng: np.random.Generator, names: tuple[str, ...], n: int, weights: np.ndarray | None = None
) -> np.ndarray:
    return rng.choice(_types(names), size=n, p=weights)


def _rural(
    rng: np.random.Generator, sc: Scenario, lane_w: float, length: float, props: _PropList
) -> tuple[dict[str, np.ndarray], list[list[tuple[float, float, int]]]]:
    half = lane_w
    shoulder = half + rng.uniform(0.6, 1.4, 2)
    grass_end = shoulder + rng.uniform(2.5, 9.0, 2)
    field_cls = CLASS_ID["field"] if rng.random() < 0.7 else CLASS_ID["grass"]  # crops or pasture
    snowy = sc.season == "winter"  # winter ground is snow-covered whatever the weather
    grass_cls = CLASS_ID["snow"] if snowy else CLASS_ID["grass"]
    field_cls = CLASS_ID["snow"] if snowy else field_cls
    shoulder_cls = CLASS_ID["snow"] if sc.weather == "snow" else CLASS_ID["shoulder"]
    classes = np.asarray([[CLASS_ID["road"], shoulder_cls, grass_cls, field_cls]] * 2, dtype=np.int64)
    bounds = np.stack([np.full(2, half), shoulder, grass_end], axis=1)

    # A few tree types dominate each road, so roads differ in character.
    tree_weights = rng.dirichlet(np.full(len(cat.TREE_TYPES), 0.6))
    fence_type = int(rng.choice(cat.FENCE_TYPES))
    wall_offset = np.full(2, np.inf)
    walls: list[list[tuple[float, float, int]]] = [[], []]
    for side, sign in enumerate((1.0, -1.0)):
        if rng.random() < 0.55:
            wall_offset[side] = grass_end[side] - 0.4
            s = 0.0
            while s < length:
                s += rng.uniform(4.0, 40.0)
                seg = rng.uniform(20.0, 90.0)
                walls[side].append((s, min(s + seg, length), fence_type))
                s += seg
        trees = _along(rng, 0.0, length, rng.uniform(6.0, 16.0), 2.0)
        lateral = shoulder[side] + 1.5 + rng.exponential(7.0, trees.size)
        if np.isfinite(wall_offset[side]):  # keep trees off the fence line
            near = np.abs(lateral - wall_offset[side]) < 0.8
            lateral[near] += 1.6
        props.add(
            trees, sign * np.minimum(lateral, 45.0), _pick(rng, cat.TREE_TYPES, trees.size, tree_weights)
        )
        bushes = _along(rng, 0.0, length, 18.0, 3.0)
        props.add(
            bushes,
            sign * (shoulder[side] + 0.8 + rng.exponential(2.5, bushes.size)),
            _pick(rng, cat.BUSH_TYPES, bushes.size),
        )
    pole_side = int(rng.integers(2))
    poles = np.arange(rng.uniform(0, 40), length, rng.uniform(40.0, 50.0))
    props.add(poles, (1.0, -1.0)[pole_side] * (shoulder[pole_side] + 1.2), cat.PROP_INDEX["utility pole"])
    cross = {
        "bounds": bounds.astype(np.float32),
        "classes": classes,
        "wall_offset": wall_offset.astype(np.float32),
    }
    return cross, walls


def _urban(
    rng: np.random.Generator, sc: Scenario, lane_w: float, length: float, props: _PropList
) -> tuple[dict[str, np.ndarray], list[list[tuple[float, float, int]]]]:
    half = lane_w
    parking = half + rng.uniform(2.1, 2.5)
    sidewalk = parking + rng.uniform(2.5, 4.5, 2)
    back = (
        CLASS_ID["snow"]
        if sc.season == "winter"
        else (CLASS_ID["grass"] if rng.random() < 0.4 else CLASS_ID["sidewalk"])
    )
    classes = np.asarray(
        [[CLASS_ID["road"], CLASS_ID["road"], CLASS_ID["sidewalk"], back]] * 2, dtype=np.int64
    )
    bounds = np.stack([np.full(2, half), np.full(2, parking), sidewalk], axis=1)
    walls: list[list[tuple[float, float, int]]] = [[], []]
    cars = cat.CAR_TYPES[sc.cars]
    lamp_gap = rng.uniform(22.0, 30.0)
    for side, sign in enumerate((1.0, -1.0)):
        s = rng.uniform(-10.0, 0.0)
        while s < length:
            width = rng.uniform(8.0, 28.0)
            walls[side].append((max(s, 0.0), min(s + width, length), int(rng.choice(cat.BUILDING_TYPES))))
            s += width + (rng.uniform(3.0, 10.0) if rng.random() < 0.35 else 0.0)
        lamps = np.arange(rng.uniform(0, lamp_gap), length, lamp_gap)
        props.add(lamps, sign * (parking + 0.6), cat.PROP_INDEX["street lamp"])
        trees = _along(rng, 0.0, length, 14.0, 6.0)
        trees = trees[rng.random(trees.size) < 0.6]
        props.add(
            trees,
            sign * (parking + rng.uniform(1.4, 2.0, trees.size)),
            _pick(rng, ("maple", "oak", "birch", "poplar"), trees.size),
            scale=0.7,
        )
        slots = np.arange(rng.uniform(0, 6.5), length, 6.5)
        slots = slots[rng.random(slots.size) < 0.45]
        props.add(
            slots,
            sign * (half + (parking - half) / 2 + rng.uniform(-0.1, 0.1, slots.size)),
            _pick(rng, cars, slots.size),
        )
    cross = {
        "bounds": bounds.astype(np.float32),
        "classes": classes,
        "wall_offset": sidewalk.astype(np.float32),
    }
    return cross, walls


def _wall_arrays(
    rng: np.random.Generator, walls: list[list[tuple[float, float, int]]]
) -> dict[str, np.ndarray]:
    n = max(1, max(len(w) for w in walls))
    out = {
        "s0": np.full((2, n), np.inf, np.float32),
        "s1": np.full((2, n), np.inf, np.float32),
        "height": np.zeros((2, n), np.float32),
        "wtype": np.full((2, n), -1, np.int64),
        "colour": np.zeros((2, n, 3), np.float32),
        "colour_id": np.full((2, n), -1, np.int64),
    }
    table = cat.colour_table()
    for side, segs in enumerate(walls):
        for j, (s0, s1, wtype) in enumerate(segs):
            wt = cat.WALL_TYPES[wtype]
            cid = cat.COLOUR_ID[str(rng.choice(wt.colours))]
            out["s0"][side, j], out["s1"][side, j] = s0, s1
            out["height"][side, j] = rng.uniform(*wt.height)
            out["wtype"][side, j] = wtype
            out["colour_id"][side, j] = cid
            out["colour"][side, j] = table[cid] * rng.uniform(0.9, 1.1)
    return out


@cache
def _colour_options(season: str) -> tuple[np.ndarray, np.ndarray]:
    """Per prop type and role, the colour ids to draw from: ids (T, R, max options), counts (T, R)."""
    options: list[list[list[int]]] = []
    for ptype in cat.PROP_TYPES:
        per_role = []
        for role in range(sp.NUM_ROLES):
            names = ptype.colours.get(role, ("grey",))
            if names == (cat.FOLIAGE,):
                names = cat.FOLIAGE_COLOURS[season]
            per_role.append([cat.COLOUR_ID[n] for n in names])
        options.append(per_role)
    width = max(len(o) for per_role in options for o in per_role)
    ids = np.zeros((len(options), sp.NUM_ROLES, width), dtype=np.int64)
    counts = np.zeros((len(options), sp.NUM_ROLES), dtype=np.int64)
    for t, per_role in enumerate(options):
        for r, o in enumerate(per_role):
            ids[t, r, : len(o)] = o
            counts[t, r] = len(o)
    return ids, counts


def _prop_arrays(
    rng: np.random.Generator,
    sc: Scenario,
    road: Road,
    s: np.ndarray,
    d: np.ndarray,
    scale: np.ndarray,
    ptype: np.ndarray,
    num_obstacles: int,
) -> dict[str, np.ndarray]:
    atlas = cat.sprite_atlas()
    n = s.size
    lo = np.asarray([[cat.PROP_TYPES[t].width[0], cat.PROP_TYPES[t].height[0]] for t in ptype]).reshape(n, 2)
    hi = np.asarray([[cat.PROP_TYPES[t].width[1], cat.PROP_TYPES[t].height[1]] for t in ptype]).reshape(n, 2)
    size = (lo + (hi - lo) * rng.random((n, 2))) * scale[:, None]
    variants = np.asarray([cat.PROP_TYPES[t].variants for t in ptype], dtype=np.int64)
    sprite = atlas.first[ptype, int(sc.season == "winter")] + (rng.random(n) * variants).astype(np.int64)
    ids, counts = _colour_options(sc.season)
    choice = (rng.random((n, sp.NUM_ROLES)) * counts[ptype]).astype(np.int64)
    colour_ids = np.take_along_axis(ids[ptype], choice[..., None], axis=2)[..., 0]
    brightness = rng.uniform(0.88, 1.12, (n, 1, 1)).astype(np.float32)
    palette = cat.colour_table()[colour_ids] * brightness
    glow = np.zeros((n, sp.NUM_ROLES), dtype=bool)
    if sc.time == "night":
        is_lamp = np.asarray([cat.PROP_TYPES[t].subtype == "street lamp" for t in ptype], dtype=bool).reshape(
            n
        )
        glow[:, sp.LIGHT] = is_lamp | (np.arange(n) < num_obstacles)  # stopped obstacles show tail lights
    x, y, _ = road.offset_point(s[None, :], d[None, :], np.zeros(1, dtype=np.int64))
    return {
        "x": x[0].astype(np.float32),
        "y": y[0].astype(np.float32),
        "width": size[:, 0].astype(np.float32),
        "height": size[:, 1].astype(np.float32),
        "sprite": sprite,
        "flip": rng.random(n) < 0.5,
        "palette": palette.astype(np.float32),
        "glow": glow,
        "ptype": ptype.astype(np.int64),
        "colour": colour_ids[:, sp.PRIMARY],
        "owner": np.arange(n, dtype=np.int64),
    }


def actor_types(sc: Scenario) -> tuple[str, ...]:
    """The obstacle subtypes of a scenario's actor."""
    return cat.CAR_TYPES[sc.cars] if sc.actor == "car" else cat.ACTOR_TYPES[sc.actor]


def _actors(
    rng: np.random.Generator, sc: Scenario, road: Road, s_centre: np.ndarray, lateral_m: float
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Obstacles in the ego lane with footprint centres at `s_centre`: (obstacle arrays, their props).

    A billboard stands at the obstacle's rear face, the side the ego car approaches. Long obstacles
    (cars) get a second one at their front face, hidden behind the first on approach: it keeps the
    obstacle in view while the ego passes alongside, the cue for when to return to the lane.
    """
    n = s_centre.size
    ptype = _pick(rng, actor_types(sc), n)
    depth_lo = np.asarray([cat.PROP_TYPES[t].depth[0] for t in ptype]).reshape(n)
    depth_hi = np.asarray([cat.PROP_TYPES[t].depth[1] for t in ptype]).reshape(n)
    length = depth_lo + (depth_hi - depth_lo) * rng.random(n)
    d = -road.half_width[0] / 2 + rng.uniform(-lateral_m, lateral_m, n)
    props = _prop_arrays(rng, sc, road, s_centre - length / 2, d, np.ones(n), ptype, num_obstacles=n)
    long = np.nonzero(length >= _LONG_OBSTACLE_M)[0]
    front = {k: v[long].copy() for k, v in props.items()}
    front["x"], front["y"], _ = (
        a[0].astype(np.float32)
        for a in road.offset_point(
            (s_centre + length / 2)[long][None, :], d[long][None, :], np.zeros(1, dtype=np.int64)
        )
    )
    front["glow"][:] = False
    props = {k: np.concatenate([props[k], front[k]]) for k in props}
    obstacles = {
        "s": s_centre.astype(np.float64),
        "d": d,
        "length": length,
        "width": props["width"][:n].astype(np.float64),
        "prop": np.arange(n, dtype=np.int64),
    }
    return obstacles, props


def _backdrop(rng: np.random.Generator, sc: Scenario, look: Look) -> dict[str, np.ndarray]:
    bins = np.arange(HORIZON_BINS)
    if sc.scene == "urban":
        profile = np.zeros(HORIZON_BINS)
        edges = np.cumsum(rng.integers(6, 30, HORIZON_BINS // 6))
        edges = edges[edges < HORIZON_BINS]
        for a, b in zip(np.concatenate(([0], edges)), np.concatenate((edges, [HORIZON_BINS])), strict=True):
            profile[a:b] = rng.uniform(0.02, 0.12)
        label = CLASS_ID["building"]
    else:
        phase = rng.uniform(0, 2 * np.pi, 3)
        wave = sum(
            np.sin(bins * 2 * np.pi * k / HORIZON_BINS + p) / k
            for k, p in zip((3, 7, 17), phase, strict=True)
        )
        profile = np.clip(0.018 + 0.012 * wave + 0.006 * rng.random(HORIZON_BINS), 0.0, None)
        profile[np.sin(bins * 2 * np.pi * 2 / HORIZON_BINS + phase[0]) > 0.7] *= 0.3  # open stretches
        label = CLASS_ID["tree"]
    return {
        "profile": profile.astype(np.float32),
        "label": np.asarray(label, dtype=np.int64),
        "colour": look.horizon_colour,
    }


def generate_env(
    sc: Scenario, seed: int, config: WorldConfig, obstacle_s: np.ndarray | None = None
) -> dict[str, dict[str, np.ndarray]]:
    """All arrays of one environment. `obstacle_s` overrides where obstacles stand (footprint centres)."""
    # Separate streams per part: with one seed, scenarios that differ only in season, weather, time or
    # actor share the road and the roadside layout, so conditions can be compared on the same drive.
    rng_road, rng_look, rng_props, rng_obstacles, rng_backdrop = (
        np.random.default_rng([seed, part]) for part in range(5)
    )
    length = config.road_length_m
    road_item = generate_road(rng_road, sc.scene, length, config.ds)
    road_item["ds"] = config.ds
    road = Road.collate([road_item])
    lane_w = float(road_item["lane_width"])
    look = scenario_look(sc, rng_look)
    rng = rng_obstacles

    if obstacle_s is None:
        obstacle_s = np.zeros(0)
        if config.obstacles:
            first = config.start_s + rng.uniform(*config.first_obstacle_m)
            gaps = rng.uniform(*config.obstacle_gap_m, int(length / config.obstacle_gap_m[0]) + 1)
            obstacle_s = first + np.concatenate(([0.0], np.cumsum(gaps)))
            obstacle_s = obstacle_s[obstacle_s < length - 60.0]
    obs, actors = _actors(rng, sc, road, np.asarray(obstacle_s, dtype=np.float64), config.obstacle_lateral_m)
    props = _PropList()
    cross, walls = (_urban if sc.scene == "urban" else _rural)(rng_props, sc, lane_w, length, props)
    s, d, scale, ptype = props.arrays()
    roadside = _prop_arrays(rng_props, sc, road, s, d, scale, ptype, num_obstacles=0)
    # Obstacles take the first prop slots (Obstacles.prop points at them).
    roadside["owner"] += actors["owner"].size
    prop_arrays = {k: np.concatenate([actors[k], roadside[k]]) for k in actors}
    look_item = {
        f.name: np.asarray(getattr(look, f.name), dtype=np.float32) for f in dataclasses.fields(look)
    }
    return {
        "road": road_item,
        "cross": cross,
        "look": look_item,
        "props": prop_arrays,
        "walls": _wall_arrays(rng_props, walls),
        "obstacles": obs,
        "backdrop": _backdrop(rng_backdrop, sc, look),
    }


_PART_TYPES = {
    "road": Road,
    "cross": CrossSection,
    "look": Look,
    "props": Props,
    "walls": Walls,
    "obstacles": Obstacles,
    "backdrop": Backdrop,
}


def build_world(
    scenarios: list[Scenario],
    seeds: list[int],
    config: WorldConfig | None = None,
    obstacle_s: list[np.ndarray] | None = None,
) -> World:
    """Generate and batch one world per (scenario, seed)."""
    config = config or WorldConfig()
    if len(scenarios) != len(seeds) or not scenarios:
        raise ValueError(
            f"scenarios and seeds must be non-empty and of equal length, got "
            f"{len(scenarios)} and {len(seeds)}"
        )
    items = [
        generate_env(sc, int(seed), config, None if obstacle_s is None else obstacle_s[i])
        for i, (sc, seed) in enumerate(zip(scenarios, seeds, strict=True))
    ]
    parts = {name: cls.collate([item[name] for item in items]) for name, cls in _PART_TYPES.items()}
    return World(list(scenarios), [int(s) for s in seeds], **parts)
