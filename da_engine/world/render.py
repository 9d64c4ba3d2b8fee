"""Batched first-person renderer with exact per-pixel labels.

The camera is a level pinhole at `mount_height_m`, so every image row below the horizon sees the flat
ground at one forward distance z_r. The road centreline is located once per row in the camera frame
(lateral offset, arc length, relative heading), and each ground pixel's road coordinates (s, d) follow
in closed form - the ground costs a handful of tensor ops over (B, rows, W).

Layers, nearest wins per pixel (a z-buffer on forward depth):
- ground: road, markings, shoulder/parking strip, grass/field/snow or sidewalk by the signed lateral
  offset d (a per-environment lookup table over d) plus the dashed centre line;
- walls: building facades and fences along the line |d| = wall_offset, ray cast per column from the
  ground rows; fences are see-through between posts and rails;
- billboards: trees, bushes, poles, cars, animals, pedestrians, obstacles; sprites sampled per pixel and
  resolved among themselves with a scatter-min over (depth, slot) keys, so overlaps are deterministic;
- backdrop (distant treeline or skyline) and sky above the horizon.

The frame buffer is palette-indexed: layers write a label, a colour index into one per-call colour
table, a scalar shade (texture, sprite shading) and a depth. The label of a pixel is the class of the
layer that wrote its colour index, so the label map is exactly what was drawn. A last pass looks the
colours up and applies light (ambient, headlight cone), haze, contrast and rain/snow overlays, which
change colours only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from da_engine.world import catalog as cat
from da_engine.world import sprites as sp
from da_engine.world.labels import CLASS_ID
from da_engine.world.layout import HORIZON_BINS, World
from da_engine.world.look import Look

_DEPTH_SCALE = 1024.0  # z-buffer key resolution: 1 mm
_SLOT_BITS = 24
# Ground cross-section tables: signed lateral offset d in [-_LUT_HALF_M, _LUT_HALF_M) at 1/_LUT_RES m.
_LUT_RES = 20
_LUT_HALF_M = 60.0
_LUT_BINS = int(2 * _LUT_HALF_M * _LUT_RES)
# Fixed entries at the start of the colour table.
_DARK_GLASS, _LIT_WINDOW, _STAR = 0, 1, 2
_FIXED_COLOURS = ((0.12, 0.14, 0.17), (1.0, 0.84, 0.5), (0.85, 0.85, 0.85))


@dataclass(frozen=True)
class Camera:
    """Forward camera on the ego car; angles in degrees, distances in metres."""

    height: int = 96
    width: int = 160
    hfov_deg: float = 120.0
    mount_height_m: float = 1.4
    mount_forward_m: float = 1.5  # ahead of the ego reference point (rear axle)
    horizon_frac: float = 0.42  # image row of the horizon as a fraction of the height
    max_depth_m: float = 250.0  # ground beyond this is drawn at this depth (it is lost in haze)
    near_m: float = 0.5

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 16 <= value <= 2048:
                raise ValueError(f"Camera.{name} must be an int in [16, 2048], got {value!r}")
        if not 30.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"Camera.hfov_deg must be in [30, 170], got {self.hfov_deg}")
        if not 0.2 <= self.horizon_frac <= 0.8:
            raise ValueError(f"Camera.horizon_frac must be in [0.2, 0.8], got {self.horizon_frac}")
        if not 0.3 <= self.mount_height_m <= 5.0:
            raise ValueError(f"Camera.mount_height_m must be in [0.3, 5], got {self.mount_height_m}")
        if not 20.0 <= self.max_depth_m <= 1000.0:
            raise ValueError(f"Camera.max_depth_m must be in [20, 1000], got {self.max_depth_m}")

    @property
    def focal(self) -> float:
        return self.width / 2 / np.tan(np.radians(self.hfov_deg) / 2)

    @property
    def cx(self) -> float:
        return self.width / 2

    @property
    def cy(self) -> float:
        return self.horizon_frac * self.height

    @property
    def first_ground_row(self) -> int:
        """First image row whose centre lies below the horizon."""
        return int(np.floor(self.cy - 0.5)) + 1


@dataclass
class RenderOutput:
    """One rendered batch; arrays have a leading environment axis."""

    rgb: np.ndarray  # (B, H, W, 3) uint8
    labels: np.ndarray | None  # (B, H, W) uint8 class ids (CLASSES)
    instances: np.ndarray | None  # (B, H, W) int32: 0 = none, 1 + k = object of prop slot k, then walls
    depth: np.ndarray  # (B, H, W) float32 forward depth in metres (inf for sky)


def _value_noise(size: int, rng: np.random.Generator) -> np.ndarray:
    """Tileable multi-octave noise in [-1, 1]."""
    out = np.zeros((size, size), dtype=np.float32)
    for cells, weight in ((8, 0.5), (32, 0.3), (size, 0.2)):
        rep = size // cells
        coarse = np.kron(rng.random((cells, cells)).astype(np.float32), np.ones((rep, rep), dtype=np.float32))
        half = rep // 2  # one box blur so the octaves are not blocky
        coarse = (
            coarse
            + np.roll(coarse, half, 0)
            + np.roll(coarse, half, 1)
            + np.roll(np.roll(coarse, half, 0), half, 1)
        ) / 4
        out += weight * coarse
    out -= out.mean()
    return out / (np.abs(out).max() + 1e-6)


def _take(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table[index] along the first axis (index_select is several times faster than advanced indexing)."""
    return table.index_select(0, index.reshape(-1)).view(*index.shape, *table.shape[1:])


def _nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Flat indices where `mask` holds (index with `_take`: faster than boolean indexing per array)."""
    return torch.nonzero(mask.reshape(-1)).view(-1)


def _runs(count: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Enumerate runs: for run lengths `count` (N,), the run index and the offset of every element."""
    owner = torch.repeat_interleave(torch.arange(count.numel()), count)
    start = torch.cumsum(count, 0) - count
    return owner, torch.arange(owner.numel()) - _take(start, owner)


class _Frame:
    """Per-pixel buffers of one batch while layers are drawn (flat views for scattered writes)."""

    def __init__(self, n_env: int, h: int, w: int, instances: bool) -> None:
        self.n_env = n_env
        # Ground and sky together write every pixel of these, so they start uninitialised.
        self.label = torch.empty((n_env, h, w), dtype=torch.uint8)
        self.cidx = torch.empty((n_env, h, w), dtype=torch.int64)
        self.shade = torch.empty((n_env, h, w), dtype=torch.float32)
        self.depth = torch.empty((n_env, h, w), dtype=torch.float32)
        self.glow = torch.zeros((n_env, h, w), dtype=torch.bool)
        self.instance = torch.zeros((n_env, h, w), dtype=torch.int32) if instances else None

    def write(
        self,
        pix: torch.Tensor,
        label: torch.Tensor,
        cidx: torch.Tensor,
        shade: torch.Tensor | float,
        depth: torch.Tensor,
        glow: torch.Tensor | bool,
        instance: torch.Tensor | None,
    ) -> None:
        self.label.view(-1)[pix] = label
        self.cidx.view(-1)[pix] = cidx
        self.shade.view(-1)[pix] = shade
        self.depth.view(-1)[pix] = depth
        self.glow.view(-1)[pix] = glow
        if self.instance is not None and instance is not None:
            self.instance.view(-1)[pix] = instance.to(torch.int32)


@dataclass
class _Palette:
    """Offsets of the blocks of this call's colour table."""

    ground: int
    classes: int
    sky: int
    backdrop: int
    walls: int
    props: int


class Renderer:
    """Renders `World` batches from ego poses. One instance per camera; holds precomputed tables."""

    def __init__(self, camera: Camera | None = None) -> None:
        self.camera = cam = camera or Camera()
        rng = np.random.default_rng(1234)
        h, w = cam.height, cam.width
        self.rows = torch.arange(h, dtype=torch.float32)[:, None] + 0.5  # pixel centres (H, 1)
        self.k_u = (torch.arange(w, dtype=torch.float32)[None, :] + 0.5 - cam.cx) / cam.focal  # tan, right +
        self.r0 = cam.first_ground_row
        ground_rows = self.rows[self.r0 :, 0]
        self.z_rows = (cam.focal * cam.mount_height_m / (ground_rows - cam.cy)).clamp(max=cam.max_depth_m)
        self.row_weight = torch.arange(1, self.z_rows.numel() + 1, dtype=torch.int16)[None, :, None]
        self.y_pix = -self.k_u * self.z_rows[:, None]  # (R, W) lateral of each ground pixel, left positive
        # Flat 256 x 256 noise texture, indexed (row << 8) | col.
        self.noise = torch.from_numpy(_value_noise(256, rng)).view(-1)
        self.streaks = torch.from_numpy(self._streak_texture(rng, 2 * h, 2 * w))
        self.flakes = torch.from_numpy(self._flake_texture(rng, 2 * h, 2 * w))
        self.star_field = torch.from_numpy(rng.random((h, HORIZON_BINS)).astype(np.float32))
        elev = ((cam.cy - self.rows[: self.r0]) / cam.focal).clamp(min=0.0)  # tan of the elevation angle
        self.sky_elev = elev
        self.sky_t = (elev / max(cam.cy / cam.focal, 1e-6)).clamp(0, 1) ** 0.7  # gradient position
        atlas = cat.sprite_atlas()
        self.atlas_role = torch.from_numpy(atlas.role.astype(np.int64))
        self.atlas_shade = torch.from_numpy(atlas.shade)
        self.atlas_label = torch.from_numpy(atlas.label.astype(np.uint8))
        self.wall_label = torch.tensor([CLASS_ID[t.kind] for t in cat.WALL_TYPES], dtype=torch.uint8)
        self.wall_style = torch.tensor([t.style for t in cat.WALL_TYPES], dtype=torch.int64)
        self.fixed_colours = torch.tensor(_FIXED_COLOURS, dtype=torch.float32)

    @staticmethod
    def _streak_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        tex = np.zeros((h, w), dtype=np.float32)
        n = h * w // 60
        y0, x0 = rng.integers(0, h, n), rng.integers(0, w, n)
        length = rng.integers(4, 9, n)
        for t in range(9):  # slanted streaks, brighter in the middle
            on = t < length
            tex[(y0[on] + t) % h, (x0[on] + t // 4) % w] = 0.6 + 0.4 * np.sin(np.pi * t / length[on])
        return tex

    @staticmethod
    def _flake_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
        tex = (rng.random((h, w)) < 0.012).astype(np.float32)
        big = rng.random((h, w)) < 0.003
        for shifted in (big, np.roll(big, 1, 0), np.roll(big, 1, 1)):
            tex[shifted] = 1.0
        return tex * rng.uniform(0.6, 1.0, (h, w)).astype(np.float32)

    # --- main entry ----------------------------------------------------------------------------------------

    def render(
        self,
        world: World,
        x: np.ndarray,
        y: np.ndarray,
        heading: np.ndarray,
        s_guess: np.ndarray,
        frame_seed: np.ndarray | None = None,
        labels: bool = True,
        instances: bool = False,
    ) -> RenderOutput:
        """Render every environment of `world` from ego poses (x, y, heading) (B,) near arc lengths s_guess.

        `frame_seed` (B,) moves the rain/snow overlay between frames (e.g. the step index).
        """
        cam = self.camera
        n_env = world.num_envs
        x, y, heading = (np.asarray(a, dtype=np.float64).reshape(n_env) for a in (x, y, heading))
        cam_x = x + np.cos(heading) * cam.mount_forward_m
        cam_y = y + np.sin(heading) * cam.mount_forward_m
        s_cam, _, _ = world.road.project(
            cam_x, cam_y, np.asarray(s_guess, dtype=np.float64) + cam.mount_forward_m
        )
        frame_seed = (
            np.zeros(n_env, dtype=np.int64) if frame_seed is None else np.asarray(frame_seed, np.int64)
        )

        lc, sc, rel = self._centreline_rows(world, cam_x, cam_y, heading, s_cam)
        # Road coordinates of every ground pixel (env, ground row, column).
        dyc = self.y_pix[None] - lc[:, :, None]
        d = dyc * torch.cos(rel)[:, :, None]
        s = sc[:, :, None] + dyc * torch.sin(rel)[:, :, None]

        table, offsets = self._colour_table(world)
        frame = _Frame(n_env, cam.height, cam.width, instances)
        self._ground(frame, world, offsets, d, s)
        self._sky(frame, world, offsets, heading)
        self._walls(frame, world, offsets, d, s)
        self._billboards(frame, world, offsets, cam_x, cam_y, heading)
        rgb = self._shade(frame, world, table, frame_seed)
        return RenderOutput(
            rgb=rgb.numpy(),
            labels=frame.label.numpy() if labels else None,
            instances=frame.instance.numpy() if instances else None,
            depth=frame.depth.numpy(),
        )

    # --- tables ------------------------------------------------------------------------------------------

    def _centreline_rows(
        self, world: World, cam_x: np.ndarray, cam_y: np.ndarray, cam_h: np.ndarray, s_cam: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per ground row: the centreline's lateral offset, arc length and heading relative to the camera."""
        road, cam = world.road, self.camera
        n_env, m = road.x.shape
        span = int(np.ceil((10.0 + 1.05 * cam.max_depth_m) / road.ds)) + 2
        start = np.clip(np.floor((s_cam - 10.0) / road.ds).astype(np.int64), 0, max(m - span, 0))
        idx = np.minimum(start[:, None] + np.arange(span)[None, :], m - 1)
        rows = np.arange(n_env)[:, None]
        dx, dy = road.x[rows, idx] - cam_x[:, None], road.y[rows, idx] - cam_y[:, None]
        cos_h, sin_h = np.cos(cam_h)[:, None], np.sin(cam_h)[:, None]
        forward = np.maximum.accumulate(dx * cos_h + dy * sin_h, axis=1)  # monotone for searchsorted
        f_t = torch.from_numpy(forward.astype(np.float32))
        z = self.z_rows.expand(n_env, -1).contiguous()
        hi = torch.searchsorted(f_t, z).clamp(1, span - 1)
        lo = hi - 1
        f_lo, f_hi = f_t.gather(1, lo), f_t.gather(1, hi)
        t = ((z - f_lo) / (f_hi - f_lo).clamp(min=1e-6)).clamp(0.0, 1.0)

        def interp(a: np.ndarray) -> torch.Tensor:
            a_t = torch.from_numpy(a.astype(np.float32))
            return torch.lerp(a_t.gather(1, lo), a_t.gather(1, hi), t)

        lateral = -dx * sin_h + dy * cos_h
        return interp(lateral), interp(idx * road.ds), interp(road.heading[rows, idx] - cam_h[:, None])

    def _ground_tables(self, world: World) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per env, the ground's class / colour / texture amplitude over signed d in 5 cm bins, flattened.

        Everything of the cross-section that depends on d alone (class bands, edge lines, crop rows,
        sidewalk joints) is folded into the table, so a ground pixel costs one lookup. Cached in the
        world; only envs replaced since the last call (new versions) are recomputed.
        """
        cache = world.cache.get("ground_tables")
        if cache is None or cache["versions"].shape != world.versions.shape:
            n = world.num_envs
            cache = {
                "versions": world.versions - 1,
                "label": np.empty((n, _LUT_BINS), np.uint8),
                "colour": np.empty((n, _LUT_BINS, 3), np.float32),
                "amp": np.empty((n, _LUT_BINS), np.float32),
            }
            world.cache["ground_tables"] = cache
        stale = np.nonzero(cache["versions"] != world.versions)[0]
        if stale.size:
            cross, look = world.cross, world.look
            d = (np.arange(_LUT_BINS) + 0.5) / _LUT_RES - _LUT_HALF_M  # bin centres (L,)
            ad = np.abs(d)[None, :]
            side = (d < 0).astype(np.int64)  # 0 = left, 1 = right
            bucket = (ad[..., None] >= cross.bounds[stale][:, side]).sum(axis=2)  # (E, L)
            label = cross.classes[stale[:, None], side[None, :], bucket]
            half = world.road.half_width[stale, None]
            edge_line = (ad >= half - 0.25) & (ad < half - 0.1)
            label = np.where(edge_line & (label == CLASS_ID["road"]), CLASS_ID["lane_marking"], label)
            colour = np.take_along_axis(look.palette[stale], label[..., None], axis=1)
            stripes = (label == CLASS_ID["field"]) & (np.remainder(d, 1.4) < 0.7)[None, :]
            joints = (label == CLASS_ID["sidewalk"]) & (np.remainder(d, 1.5) < 0.08)[None, :]
            cache["colour"][stale] = colour * (1.0 - 0.16 * stripes - 0.18 * joints)[..., None]
            cache["label"][stale] = label
            cache["amp"][stale] = np.take_along_axis(look.texture[stale], label, axis=1)
            cache["versions"][stale] = world.versions[stale]
        return (
            torch.from_numpy(cache["label"]).view(-1),
            torch.from_numpy(cache["colour"]).view(-1, 3),
            torch.from_numpy(cache["amp"]).view(-1),
        )

    def _colour_table(self, world: World) -> tuple[torch.Tensor, _Palette]:
        """All colours this call can draw, in blocks: fixed, ground bins, classes, sky rows, backdrop,
        wall segments, prop roles."""
        look = world.look
        t = self.sky_t[:, 0].numpy()[None, :, None]
        sky = (look.sky_horizon[:, None, :] * (1 - t) + look.sky_top[:, None, :] * t).astype(np.float32)
        blocks = [
            self.fixed_colours,
            self._ground_tables(world)[1],
            torch.from_numpy(look.palette.reshape(-1, 3)),
            torch.from_numpy(sky.reshape(-1, 3)),
            torch.from_numpy(world.backdrop.colour),
            torch.from_numpy(world.walls.colour.reshape(-1, 3)),
            torch.from_numpy(world.props.palette.reshape(-1, 3)),
        ]
        starts = np.cumsum([0] + [b.shape[0] for b in blocks])
        return torch.cat(blocks), _Palette(*(int(v) for v in starts[1:7]))

    # --- layers ------------------------------------------------------------------------------------------

    def _ground(self, f: _Frame, world: World, pal: _Palette, d: torch.Tensor, s: torch.Tensor) -> None:
        label_t, _, amp_t = self._ground_tables(world)
        q = ((d + _LUT_HALF_M) * _LUT_RES).long().clamp_(0, _LUT_BINS - 1)
        q += (torch.arange(f.n_env) * _LUT_BINS)[:, None, None]
        label = _take(label_t, q)
        cidx = q + pal.ground
        # Dashed centre line: 3 m dashes every 9 m.
        centre = (d.abs() < 0.075) & (torch.remainder(s, 9.0) < 3.0)
        label = torch.where(centre, CLASS_ID["lane_marking"], label)
        marking = pal.classes + torch.arange(f.n_env) * world.look.palette.shape[1] + CLASS_ID["lane_marking"]
        cidx = torch.where(centre, marking[:, None, None], cidx)
        r0 = self.r0
        f.label[:, r0:] = label
        f.cidx[:, r0:] = cidx
        noise = _take(self.noise, (((s * 3.0).long() & 255) << 8) | ((d * 3.0).long() & 255))
        f.shade[:, r0:] = 1.0 + _take(amp_t, q) * noise
        f.depth[:, r0:] = self.z_rows[None, :, None]

    def _sky(self, f: _Frame, world: World, pal: _Palette, heading: np.ndarray) -> None:
        cam, r0, n_env = self.camera, self.r0, f.n_env
        elev = self.sky_elev[None]  # (1, r0, 1)
        # Bearing of each column in the world, so clouds, stars and the backdrop stay put when turning.
        bearing = torch.from_numpy(heading.astype(np.float32))[:, None] + torch.atan(-self.k_u)  # (B, W)
        bins = (torch.remainder(bearing / (2 * np.pi), 1.0) * HORIZON_BINS).long() % HORIZON_BINS
        env = torch.arange(n_env)[:, None, None]
        # Distant treeline / skyline: in front of the sky, behind everything else.
        profile = torch.from_numpy(world.backdrop.profile).gather(1, bins)  # (B, W)
        hill = elev < profile[:, None, :]
        sky_label = torch.where(
            hill, torch.from_numpy(world.backdrop.label.astype(np.uint8))[:, None, None], CLASS_ID["sky"]
        )
        cidx = torch.where(hill, pal.backdrop + env, pal.sky + env * r0 + torch.arange(r0)[None, :, None])
        noise = _take(self.noise, (((elev * 400).long() & 255) << 8) | (bins[:, None, :] & 255))  # (B, r0, W)
        shade = torch.where(hill, 1.0 + 0.1 * noise, 1.0 + 0.12 * noise)  # foliage texture / clouds
        f.depth[:, :r0] = torch.where(hill, cam.max_depth_m, float("inf"))
        star_envs = np.nonzero(world.look.stars > 0)[0]
        if star_envs.size:
            e = torch.from_numpy(star_envs)
            stars = (
                self.star_field[torch.arange(r0)[None, :, None], bins[e][:, None, :]]
                > 1.0 - torch.from_numpy(world.look.stars[star_envs])[:, None, None]
            )
            stars &= (elev > 0.05) & ~hill[e]
            cidx[e] = torch.where(stars, _STAR, cidx[e])
            f.glow[e, :r0] = stars
        f.label[:, :r0] = sky_label
        f.cidx[:, :r0] = cidx
        f.shade[:, :r0] = shade

    def _walls(self, f: _Frame, world: World, pal: _Palette, d: torch.Tensor, s: torch.Tensor) -> None:
        """Ray-cast facades and fences: per column, the nearest ground row beyond the wall line gives the
        hit distance (interpolated to the line); the wall spans the rows between its foot and its top."""
        cam, walls = self.camera, world.walls
        h, w = cam.height, cam.width
        z, n_rows = self.z_rows, self.z_rows.numel()
        n_seg = walls.s0.shape[2]
        for side, sign in ((0, 1.0), (1, -1.0)):
            offset = world.cross.wall_offset[:, side]
            envs = np.nonzero(np.isfinite(offset) & (walls.wtype[:, side] >= 0).any(axis=1))[0]
            if envs.size == 0:
                continue
            env_t = torch.from_numpy(envs)
            subset = envs.size < f.n_env
            d_e = d[env_t] if subset else d
            s_e = s[env_t] if subset else s
            off = torch.from_numpy(offset[envs])[:, None, None]
            beyond = d_e >= off if sign > 0 else d_e <= -off
            r_a = (beyond * self.row_weight).amax(dim=1).long() - 1  # nearest row beyond the line, (E, W)
            has = r_a >= 0
            r_a = r_a.clamp(min=0)
            r_b = (r_a + 1).clamp(max=n_rows - 1)  # the row in front of the wall line (or the bottom row)
            e_a = d_e.gather(1, r_a[:, None]).squeeze(1) * sign - off[:, 0]
            e_b = d_e.gather(1, r_b[:, None]).squeeze(1) * sign - off[:, 0]
            t = torch.where(r_b > r_a, e_b / (e_b - e_a).clamp(min=1e-6), 0.0).clamp(0, 1)
            z_hit = torch.lerp(z[r_b], z[r_a], t)
            s_hit = torch.lerp(
                s_e.gather(1, r_b[:, None]).squeeze(1), s_e.gather(1, r_a[:, None]).squeeze(1), t
            )
            s0 = torch.from_numpy(walls.s0[envs, side])
            seg = (torch.searchsorted(s0, s_hit.contiguous(), right=True) - 1).clamp(min=0)
            wtype = torch.from_numpy(walls.wtype[envs, side]).gather(1, seg)
            height = torch.from_numpy(walls.height[envs, side]).gather(1, seg)
            has &= (wtype >= 0) & (s_hit >= s0.gather(1, seg))
            has &= s_hit < torch.from_numpy(walls.s1[envs, side]).gather(1, seg)
            top = (
                torch.ceil(cam.cy - cam.focal * (height - cam.mount_height_m) / z_hit - 0.5)
                .clamp(0, h)
                .long()
            )
            foot = torch.ceil(cam.cy + cam.focal * cam.mount_height_m / z_hit - 0.5).clamp(0, h).long()
            col, local = _runs(torch.where(has, foot - top, 0).clamp(min=0).view(-1))
            if col.numel() == 0:
                continue
            # Everything that depends on the column only (where along the wall) is computed per column.
            s_c, kind_c, height_c = s_hit.view(-1), wtype.view(-1).clamp(min=0), height.view(-1)
            style_c = _take(self.wall_style, kind_c)
            env_c = env_t.repeat_interleave(w)
            bay = torch.remainder(s_c, 3.0)
            bays_c = (style_c == 0) & (bay > 0.7) & (bay < 2.3)  # window columns of plain facades
            glass_c = (style_c == 1) & (torch.remainder(s_c, 1.6) > 0.12)  # between mullions
            post_c = (style_c == 2) & (torch.remainder(s_c, 2.5) < 0.12)
            picket_c = (style_c == 3) & (torch.remainder(s_c, 0.18) < 0.09)
            fence_c = style_c >= 2
            # A fixed hash of (bay, floor) decides which windows are lit at night.
            hash_c = torch.floor(s_c / 3.0) * 7.31 + side * 1.7
            lit_frac_c = _take(torch.from_numpy(world.look.lit_windows), env_c)
            noise_c = ((s_c * 4).long() & 255) << 8
            cidx_c = pal.walls + (env_c * 2 + side) * n_seg + seg.view(-1)
            inst_c = 1 + world.props.sprite.shape[1] + side * n_seg + seg.view(-1)
            pix_c = env_c * (h * w) + torch.arange(w).repeat(envs.size)
            # One entry per wall pixel from here on; drop the hidden ones first.
            v = _take(top.view(-1), col) + local
            zc = _take(z_hit.view(-1), col)
            pix = _take(pix_c, col) + v * w
            front = _nonzero(zc < _take(f.depth.view(-1), pix))
            col, v, zc, pix = _take(col, front), _take(v, front), _take(zc, front), _take(pix, front)
            hgt = cam.mount_height_m - (v.float() + 0.5 - cam.cy) * zc / cam.focal
            rel_h = hgt / _take(height_c, col).clamp(min=1e-3)
            if bool(fence_c.any()):  # fences are see-through between posts and rails
                rails = ((rel_h - 0.35).abs() < 0.07) | ((rel_h - 0.85).abs() < 0.07)
                bar = (rel_h - 0.6).abs() < 0.06
                solid = ~_take(fence_c, col) | _take(post_c, col) | _take(picket_c, col)
                solid |= (_take(style_c == 2, col) & rails) | (_take(style_c == 3, col) & bar)
                keep = _nonzero(solid)
                col, zc, pix, hgt, rel_h = (_take(a, keep) for a in (col, zc, pix, hgt, rel_h))
            floor = torch.remainder(hgt, 3.2)
            window = _take(bays_c, col) & (floor > 1.0) & (floor < 2.4) & (hgt > 2.5)
            glass = _take(glass_c, col) & (torch.remainder(hgt, 3.6) > 0.35)
            lit_hash = torch.remainder((_take(hash_c, col) + torch.floor(hgt / 3.2) * 3.17) * 43.7, 1.0)
            lit = (window | glass) & (lit_hash < _take(lit_frac_c, col))
            cidx = torch.where(window, _DARK_GLASS, _take(cidx_c, col))
            cidx = torch.where(lit, _LIT_WINDOW, cidx)
            grain = 1.0 + 0.06 * _take(self.noise, _take(noise_c, col) | ((hgt * 4).long() & 255))
            plain = _take(style_c <= 1, col)
            shade = grain * (1.0 - 0.3 * (plain & (rel_h > 0.96)))  # darker cornice
            shade = torch.where(glass, 0.75 + 0.3 * (1.0 - rel_h), shade)  # sky reflected in glass
            shade = torch.where(window | lit, 1.0, shade)
            kind = _take(kind_c, col)
            f.write(pix, _take(self.wall_label, kind), cidx, shade, zc, lit, _take(inst_c, col))

    def _billboards(
        self,
        f: _Frame,
        world: World,
        pal: _Palette,
        cam_x: np.ndarray,
        cam_y: np.ndarray,
        heading: np.ndarray,
    ) -> None:
        cam, props = self.camera, world.props
        dx, dy = props.x - cam_x[:, None].astype(np.float32), props.y - cam_y[:, None].astype(np.float32)
        cos_h, sin_h = (
            np.cos(heading)[:, None].astype(np.float32),
            np.sin(heading)[:, None].astype(np.float32),
        )
        z = dx * cos_h + dy * sin_h
        lat = -dx * sin_h + dy * cos_h
        visible = (props.sprite >= 0) & (z > cam.near_m) & (z < cam.max_depth_m)
        visible &= np.abs(lat) - props.width / 2 < z * (cam.cx / cam.focal) + 1.0
        # A second face of an object (a car's front) shows only once its first face is behind the camera.
        first_face_z = np.take_along_axis(z, np.maximum(props.owner, 0), axis=1)
        visible &= (props.owner == np.arange(z.shape[1])[None, :]) | (first_face_z <= cam.near_m)
        env, slot = np.nonzero(visible)
        if env.size == 0:
            return
        # Screen rectangle of each visible billboard and the pixels whose centres it covers.
        zt = torch.from_numpy(z[env, slot])
        xc = cam.cx - cam.focal * torch.from_numpy(lat[env, slot]) / zt
        half_w = cam.focal * torch.from_numpy(props.width[env, slot]) / (2 * zt)
        y_bot = cam.cy + cam.focal * cam.mount_height_m / zt
        y_top = cam.cy - cam.focal * (torch.from_numpy(props.height[env, slot]) - cam.mount_height_m) / zt
        u_lo, u_hi = torch.ceil(xc - half_w - 0.5).long(), torch.ceil(xc + half_w - 0.5).long()
        v_lo, v_hi = torch.ceil(y_top - 0.5).long(), torch.ceil(y_bot - 0.5).long()
        u0, v0 = u_lo.clamp(0, cam.width), v_lo.clamp(0, cam.height)
        nu = (u_hi.clamp(0, cam.width) - u0).clamp(min=0)
        nv = (v_hi.clamp(0, cam.height) - v0).clamp(min=0)
        # The sprite is stretched over the covered pixels (texel at each pixel's centre within that
        # range), so even a 2-pixel-wide far object shows its middle rather than its transparent edge.
        size = self.atlas_role.shape[1]
        scale_u = size / (u_hi - u_lo).clamp(min=1).float()
        scale_v = size / (v_hi - v_lo).clamp(min=1).float()
        env_t = torch.from_numpy(env)
        # Enumerate covered rows, then the pixels of each row (no integer division per pixel).
        row_obj, row_k = _runs(nv)
        if row_obj.numel() == 0:
            return
        v = _take(v0, row_obj) + row_k
        tv = (
            ((v - _take(v_lo, row_obj)).float() + 0.5)
            .mul_(_take(scale_v, row_obj))
            .long()
            .clamp_(max=size - 1)
        )
        sprite = torch.from_numpy(props.sprite[env, slot])
        row_texel = (_take(sprite, row_obj) * size + tv) * size
        row_pix = (_take(env_t, row_obj) * cam.height + v) * cam.width
        px_row, px_k = _runs(_take(nu, row_obj))
        if px_row.numel() == 0:
            return
        obj = _take(row_obj, px_row)
        u = _take(u0, obj) + px_k
        tu = ((u - _take(u_lo, obj)).float() + 0.5).mul_(_take(scale_u, obj)).long().clamp_(max=size - 1)
        tu = torch.where(_take(torch.from_numpy(props.flip[env, slot]), obj), size - 1 - tu, tu)
        texel = _take(row_texel, px_row) + tu
        pix = _take(row_pix, px_row) + u
        opaque = _nonzero(_take(self.atlas_role.view(-1), texel) != sp.TRANSPARENT)
        obj, texel, pix = _take(obj, opaque), _take(texel, opaque), _take(pix, opaque)
        # Nearest billboard per pixel: scatter-min of (depth, slot) keys; ties cannot happen. Only
        # scattered entries of zbuf are read back, so it needs no initial value.
        depth_o = _take(zt, obj)
        key = ((depth_o * _DEPTH_SCALE).long() << _SLOT_BITS) | _take(torch.from_numpy(slot), obj)
        zbuf = torch.empty((f.n_env * cam.height * cam.width,), dtype=torch.int64)
        zbuf.scatter_reduce_(0, pix, key, reduce="amin", include_self=False)
        win = _nonzero((key == _take(zbuf, pix)) & (depth_o <= _take(f.depth.view(-1), pix)))
        obj, texel, pix, depth_o = _take(obj, win), _take(texel, win), _take(pix, win), _take(depth_o, win)
        role = _take(self.atlas_role.view(-1), texel)
        slot_o = _take(torch.from_numpy(slot), obj)
        role_index = (_take(env_t, obj) * props.sprite.shape[1] + slot_o) * sp.NUM_ROLES + role
        glow = _take(torch.from_numpy(props.glow).view(-1), role_index)
        label = _take(self.atlas_label, _take(sprite, obj))
        owner = _take(torch.from_numpy(props.owner[env, slot]), obj)
        f.write(
            pix,
            label,
            pal.props + role_index,
            _take(self.atlas_shade.view(-1), texel),
            depth_o,
            glow,
            owner + 1,
        )

    # --- light and weather -------------------------------------------------------------------------------

    def _shade(self, f: _Frame, world: World, table: torch.Tensor, frame_seed: np.ndarray) -> torch.Tensor:
        """Look colours up, then light, haze and contrast as one affine map per pixel.

        Colour is handled channel-major, (3, B, H, W): per-pixel factors then broadcast over the leading
        axis, which is several times faster than over an interleaved last axis.
        """
        cam, look = self.camera, world.look
        n_env, h, w = f.cidx.shape
        solid = f.depth < float("inf")
        depth = f.depth.clamp(max=cam.max_depth_m)
        # Transmittance through haze; the sky is not hazed.
        clear = torch.where(
            solid, torch.exp(depth * torch.from_numpy(-1.0 / look.visibility_m)[:, None, None]), 1.0
        )
        contrast = torch.from_numpy(look.contrast)[:, None, None]
        gain = f.shade * clear
        gain *= contrast * 255.0
        # Light only changes at night (glowing pixels exist only then too).
        dark_envs = np.nonzero((look.ambient != 1.0) | (look.headlights > 0))[0]
        if dark_envs.size:
            e = torch.from_numpy(dark_envs)
            dep, glow = depth[e], f.glow[e]
            hgt = cam.mount_height_m - (self.rows[None] - cam.cy) * dep / cam.focal
            # Low beam: a wide cone, brightest 6-30 m ahead, fading above the lamps' height.
            beam = torch.exp(-((self.k_u / 0.7) ** 2))[None] * ((dep - 2.0) / 6.0).clamp(0.0, 1.0)
            beam = beam / (1.0 + (dep / 30.0) ** 2) * torch.exp(-(hgt - 1.0).clamp(min=0.0) / 0.8)
            light = (
                torch.from_numpy(look.ambient[dark_envs])[:, None, None]
                + torch.from_numpy(look.headlights[dark_envs])[:, None, None] * beam
            )
            # Emissive pixels and the sky are not lit; lamps and lit windows also shine through haze.
            gain[e] = torch.where(
                glow, gain[e] * (0.3 + 0.7 / clear[e]), torch.where(solid[e], gain[e] * light, gain[e])
            )
            clear[e] = torch.where(glow, 0.7 + 0.3 * clear[e], clear[e])
        haze = torch.from_numpy((look.haze * look.contrast[:, None] * 255.0).T.copy())[
            :, :, None, None
        ]  # (3, B)
        base = (0.45 * 255.0 * (1.0 - contrast) + 0.5)[None]  # +0.5 rounds in the uint8 cast
        colour = torch.empty((3, n_env, h, w), dtype=torch.float32)
        index = f.cidx.view(-1)
        for c in range(3):
            torch.index_select(table[:, c].contiguous(), 0, index, out=colour[c].view(-1))
        rgb = torch.addcmul(torch.addcmul(base, (1.0 - clear)[None], haze), colour, gain[None])
        self._weather(rgb, look, frame_seed)
        out = torch.empty((n_env, h, w, 3), dtype=torch.uint8)
        out.copy_(rgb.clamp_(0.0, 255.0).permute(1, 2, 3, 0))
        return out

    def _weather(self, rgb: torch.Tensor, look: Look, frame_seed: np.ndarray) -> None:
        """Rain streaks and snowflakes over the shaded (3, B, H, W) image (they do not change labels)."""
        envs = np.nonzero((look.rain > 0) | (look.snowfall > 0))[0]
        if envs.size == 0:
            return
        cam = self.camera
        h2, w2 = self.streaks.shape
        seed = frame_seed[envs]
        ry = (
            torch.arange(cam.height)[None, :, None] + torch.from_numpy((seed * 7919) % h2)[:, None, None]
        ) % h2
        rx = (
            torch.arange(cam.width)[None, None, :] + torch.from_numpy((seed * 104729) % w2)[:, None, None]
        ) % w2
        e = torch.from_numpy(envs)
        streak = self.streaks[ry, rx] * torch.from_numpy(look.rain[envs])[:, None, None]
        flake = self.flakes[ry, rx] * torch.from_numpy(look.snowfall[envs])[:, None, None]
        part = rgb[:, e] + (0.22 * 255.0) * streak[None]
        rgb[:, e] = torch.lerp(part, torch.full_like(part, 0.95 * 255.0), flake[None])
