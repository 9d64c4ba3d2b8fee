"""Random labelled frames without an environment: training data for the built-in vision model.

`sample_frames` draws, per frame, a fresh world of the frame's scenario, an ego pose somewhere along the
road (inside the ego lane or, sometimes, anywhere on the road, with a heading error) and actors ahead
(often close). Every frame comes with its label map, an instance map and per-instance metadata (kind,
subtype, colour name, distance), enough to caption it ("a red pickup truck 12 m ahead, oak trees").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from da_engine.world import catalog as cat
from da_engine.world.layout import WorldConfig, build_world
from da_engine.world.render import Camera, Renderer
from da_engine.world.scenario import Scenario, as_scenario

_CHUNK = 64  # frames rendered per batch (bounds memory for large n)
_ROAD_M = 420.0  # long enough for the pose range plus the camera's view distance


@dataclass(frozen=True)
class Instance:
    """One object visible in a frame."""

    id: int  # value in FrameBatch.instances
    kind: str  # class name (CLASSES)
    subtype: str  # e.g. "deer", "pickup truck", "oak", "brick building"
    colour: str  # colour name, e.g. "red"
    distance: float  # forward distance from the camera to its nearest visible pixel, metres
    pixels: int  # visible pixel count


@dataclass
class FrameBatch:
    """n labelled frames; arrays lead with the frame axis."""

    rgb: np.ndarray  # (n, H, W, 3) uint8
    labels: np.ndarray  # (n, H, W) uint8 ids into CLASSES
    instances: np.ndarray  # (n, H, W) int16, 0 = no instance (ground, sky, distant backdrop)
    depth: np.ndarray | None  # (n, H, W) float32 forward depth, inf for sky (only when asked for)
    instance_meta: list[list[Instance]]  # per frame, the visible instances
    scenario: list[Scenario]  # per frame

    def __len__(self) -> int:
        return self.rgb.shape[0]


def _frame_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def _instances(world, instances: np.ndarray, depth: np.ndarray) -> list[list[Instance]]:
    """Metadata of the visible instances of each rendered frame."""
    n_slot = world.props.sprite.shape[1]
    n_seg = world.walls.s0.shape[2]
    out = []
    for b in range(instances.shape[0]):
        ids = instances[b].reshape(-1)
        size = 1 + n_slot + 2 * n_seg
        pixels = np.bincount(ids, minlength=size)
        nearest = np.full(size, np.inf, dtype=np.float32)
        np.minimum.at(nearest, ids, depth[b].reshape(-1))
        frame = []
        for iid in np.nonzero(pixels[1:])[0] + 1:
            if iid <= n_slot:
                ptype = cat.PROP_TYPES[world.props.ptype[b, iid - 1]]
                kind, subtype, colour = ptype.kind, ptype.subtype, world.props.colour[b, iid - 1]
            else:
                side, seg = divmod(int(iid) - 1 - n_slot, n_seg)
                wtype = cat.WALL_TYPES[world.walls.wtype[b, side, seg]]
                kind, subtype, colour = wtype.kind, wtype.subtype, world.walls.colour_id[b, side, seg]
            frame.append(
                Instance(
                    int(iid), kind, subtype, cat.COLOUR_NAMES[colour], float(nearest[iid]), int(pixels[iid])
                )
            )
        out.append(frame)
    return out


def sample_frames(
    scenarios: Sequence[Scenario | str],
    n: int,
    seed: int,
    height: int = 96,
    width: int = 160,
    depth: bool = False,
) -> FrameBatch:
    """Render `n` random labelled frames; frame i uses scenarios[i % len(scenarios)].

    Deterministic in (scenarios, n, seed, height, width); frame i does not depend on n. Memory is about
    6 bytes per pixel (10 with `depth`), so very large n is better drawn in several calls with
    different seeds.
    """
    if isinstance(scenarios, Scenario | str) or not len(scenarios):
        raise ValueError("scenarios must be a non-empty sequence of Scenario objects or scenario codes")
    scs = [as_scenario(sc) for sc in scenarios]
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    renderer = Renderer(Camera(height=height, width=width))
    config = WorldConfig(road_length_m=_ROAD_M, obstacles=False)
    rgb = np.empty((n, height, width, 3), dtype=np.uint8)
    labels = np.empty((n, height, width), dtype=np.uint8)
    instances = np.empty((n, height, width), dtype=np.int16)
    depths = np.empty((n, height, width), dtype=np.float32) if depth else None
    meta: list[list[Instance]] = []
    for start in range(0, n, _CHUNK):
        idx = np.arange(start, min(start + _CHUNK, n))
        seeds = [_frame_seed(int(seed), int(i)) for i in idx]
        rngs = [np.random.default_rng([s, 1]) for s in seeds]  # pose stream, separate from the world's
        s_ego = np.asarray([r.uniform(25.0, 120.0) for r in rngs])
        # Actors ahead: half of the frames have one close (6-25 m), the rest farther; a second one beyond.
        near = [r.uniform(6.0, 25.0) if r.random() < 0.5 else r.uniform(25.0, 80.0) for r in rngs]
        actors = [
            np.asarray([s + gap, s + gap + r.uniform(40.0, 90.0)])
            for s, gap, r in zip(s_ego, near, rngs, strict=True)
        ]
        world = build_world([scs[i % len(scs)] for i in idx], seeds, config, obstacle_s=actors)
        half = world.road.half_width
        in_lane = -half / 2 + np.asarray([r.uniform(-1.0, 1.0) for r in rngs])
        anywhere = np.asarray([r.uniform(-1.0, 1.0) for r in rngs]) * (half - 0.6)
        offroad = np.asarray([r.random() < 0.15 for r in rngs])
        d = np.where(offroad, anywhere, in_lane)
        heading_err = np.clip(np.asarray([r.normal(0.0, 0.08) for r in rngs]), -0.25, 0.25)
        x, y, road_h = world.road.offset_point(s_ego, d)
        out = renderer.render(
            world,
            x,
            y,
            road_h + heading_err,
            s_ego,
            frame_seed=np.asarray(seeds) % 1000003,
            labels=True,
            instances=True,
        )
        sl = slice(idx[0], idx[-1] + 1)
        if out.instances.max() > np.iinfo(np.int16).max:
            raise RuntimeError("instance ids overflow int16; render fewer objects per frame")
        rgb[sl], labels[sl], instances[sl] = out.rgb, out.labels, out.instances
        if depths is not None:
            depths[sl] = out.depth
        meta += _instances(world, out.instances, out.depth)
    return FrameBatch(rgb, labels, instances, depths, meta, [scs[i % len(scs)] for i in range(n)])
