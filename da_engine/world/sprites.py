"""Procedural sprites: billboards painted from a few primitives into a texel grid.

A sprite stores, per texel, a colour *role* (which of the instance's colours paints it; 255 means
transparent) and a shade factor (pseudo-3D shading and leaf texture). The class label of a sprite is
its object kind, so a texel is either exactly that class or nothing: the label map stays exact.
Coordinates are unit square, x to the right, y up (0 = the ground line).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

TRANSPARENT = 255
# Colour roles of an instance palette (see catalog.PropType.colours).
PRIMARY, SECONDARY, DARK, LIGHT, ACCENT, TERTIARY = range(6)
NUM_ROLES = 6


class Canvas:
    """A `size` x `size` texel grid with painter-style primitives (later calls paint over earlier ones)."""

    def __init__(self, size: int, rng: np.random.Generator) -> None:
        self.size = size
        self.rng = rng
        self.role = np.full((size, size), TRANSPARENT, dtype=np.uint8)
        self.shade = np.ones((size, size), dtype=np.float32)
        centres = (np.arange(size) + 0.5) / size
        self.x = np.broadcast_to(centres[None, :], (size, size))
        self.y = np.broadcast_to(1.0 - centres[:, None], (size, size))

    def fill(self, mask: np.ndarray, role: int, shade: float | np.ndarray = 1.0) -> None:
        self.role[mask] = role
        self.shade[mask] = (np.broadcast_to(shade, mask.shape))[mask]

    def rect(self, x0: float, y0: float, x1: float, y1: float, role: int, shade: float = 1.0) -> None:
        self.fill((self.x >= x0) & (self.x <= x1) & (self.y >= y0) & (self.y <= y1), role, shade)

    def ellipse(
        self, cx: float, cy: float, rx: float, ry: float, role: int, shade: float | np.ndarray = 1.0
    ) -> None:
        self.fill(((self.x - cx) / rx) ** 2 + ((self.y - cy) / ry) ** 2 <= 1.0, role, shade)

    def polygon(self, points: Sequence[tuple[float, float]], role: int, shade: float = 1.0) -> None:
        """Fill a convex or concave polygon (even-odd rule)."""
        inside = np.zeros(self.role.shape, dtype=bool)
        pts = list(points)
        for (xa, ya), (xb, yb) in zip(pts, pts[1:] + pts[:1], strict=True):
            crosses = (ya > self.y) != (yb > self.y)
            with np.errstate(divide="ignore", invalid="ignore"):
                x_at = xa + (self.y - ya) * (xb - xa) / (yb - ya)
            inside ^= crosses & (self.x < x_at)
        self.fill(inside, role, shade)

    def line(
        self, x0: float, y0: float, x1: float, y1: float, width: float, role: int, shade: float = 1.0
    ) -> None:
        dx, dy = x1 - x0, y1 - y0
        t = np.clip(((self.x - x0) * dx + (self.y - y0) * dy) / max(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
        dist2 = (self.x - x0 - t * dx) ** 2 + (self.y - y0 - t * dy) ** 2
        self.fill(dist2 <= (width / 2) ** 2, role, shade)

    def leafy(self, strength: float = 0.35) -> np.ndarray:
        """Per-texel shading for foliage: lit from the upper left, with clumpy noise."""
        noise = self.rng.random((self.size // 4 + 1, self.size // 4 + 1)).astype(np.float32)
        clumps = np.kron(noise, np.ones((4, 4), dtype=np.float32))[: self.size, : self.size]
        grain = self.rng.random((self.size, self.size)).astype(np.float32)
        light = 0.85 + 0.25 * (self.y - 0.5) - 0.1 * (self.x - 0.5)
        return (light + strength * (0.6 * clumps + 0.4 * grain - 0.5)).astype(np.float32)


Painter = Callable[[Canvas, bool], None]  # (canvas, winter) -> paints in place


# --- vegetation ---------------------------------------------------------------------------------------


def _trunk(c: Canvas, top: float, width: float) -> None:
    c.rect(0.5 - width / 2, 0.0, 0.5 + width / 2, top, SECONDARY, 0.9)


def _bare_branches(c: Canvas, base: float, spread: float, depth: int = 3) -> None:
    """Recursive forks: a winter crown that shows the sky between branches."""
    stack = [(0.5, base, np.pi / 2, 0.32 * (1 - base) + 0.1, 0.05)]
    for _ in range(depth):
        nxt = []
        for x, y, ang, length, width in stack:
            x1, y1 = x + np.cos(ang) * length * spread, y + np.sin(ang) * length
            c.line(x, y, x1, y1, width, SECONDARY, 0.8)
            for turn in (-0.5, 0.45):
                nxt.append((x1, y1, ang + turn + c.rng.normal(0, 0.12), length * 0.7, width * 0.65))
        stack = nxt


def paint_round_tree(c: Canvas, winter: bool) -> None:
    """Oak-like: short trunk, wide lumpy crown."""
    _trunk(c, 0.45, 0.1)
    if winter:
        _bare_branches(c, 0.4, 1.6)
        return
    shade = c.leafy()
    for _ in range(5):
        c.ellipse(
            0.5 + c.rng.uniform(-0.22, 0.22),
            0.62 + c.rng.uniform(-0.08, 0.15),
            c.rng.uniform(0.22, 0.3),
            c.rng.uniform(0.16, 0.24),
            PRIMARY,
            shade,
        )


def paint_broad_tree(c: Canvas, winter: bool) -> None:
    """Maple-like: one broad crown with a flat base."""
    _trunk(c, 0.4, 0.09)
    if winter:
        _bare_branches(c, 0.35, 1.9)
        return
    shade = c.leafy(0.3)
    c.ellipse(0.5, 0.64, 0.48, 0.32, PRIMARY, shade)
    c.ellipse(0.5 + c.rng.uniform(-0.1, 0.1), 0.8, 0.3, 0.18, PRIMARY, shade)


def paint_birch(c: Canvas, winter: bool) -> None:
    """Thin white trunk with dark marks, narrow airy crown."""
    c.rect(0.45, 0.0, 0.55, 0.8, ACCENT, 1.0)
    for y in np.linspace(0.05, 0.75, 7):
        c.rect(0.45, y, 0.5 + c.rng.uniform(-0.03, 0.05), y + 0.02, DARK, 1.0)
    if winter:
        _bare_branches(c, 0.5, 1.0, depth=2)
        return
    shade = c.leafy(0.45)
    c.ellipse(0.5, 0.68, 0.36, 0.3, PRIMARY, shade)


def paint_poplar(c: Canvas, winter: bool) -> None:
    """Tall column crown."""
    _trunk(c, 0.25, 0.12)
    if winter:
        _bare_branches(c, 0.2, 0.5)
        return
    c.ellipse(0.5, 0.58, 0.42, 0.42, PRIMARY, c.leafy(0.3))


def paint_pine(c: Canvas, winter: bool) -> None:
    """Layered triangles; winter adds snow on each layer."""
    _trunk(c, 0.2, 0.1)
    layers = int(c.rng.integers(3, 6))
    step = 0.8 / (layers + 0.8)
    for i in range(layers):
        y0 = 0.1 + i * step
        half = (0.5 - 0.35 * i / layers) * c.rng.uniform(0.85, 1.0)
        c.polygon(
            [(0.5 - half, y0), (0.5 + half, y0), (0.5, min(y0 + 1.8 * step, 1.0))], PRIMARY, 0.9 + 0.05 * i
        )
        if winter:
            tip = min(y0 + 1.8 * step, 1.0)
            c.polygon([(0.5 - half * 0.35, tip - 0.12), (0.5 + half * 0.35, tip - 0.12), (0.5, tip)], ACCENT)


def paint_spruce(c: Canvas, winter: bool) -> None:
    """Narrow cone with jagged edges."""
    _trunk(c, 0.15, 0.12)
    shade = c.leafy(0.2)
    teeth = int(c.rng.integers(7, 12))
    pts = [(0.08, 0.08)]
    for i in range(1, teeth):
        y = 0.08 + 0.92 * i / teeth
        half = 0.42 * (1 - i / teeth)
        pts += [(0.5 - half - 0.06, y - 0.04), (0.5 - half, y)]
    pts.append((0.5, 1.0))
    pts += [(1 - x, y) for x, y in reversed(pts[1:-1])]
    pts.append((0.92, 0.08))
    c.polygon(pts, PRIMARY, shade)
    if winter:
        c.fill((c.role == PRIMARY) & (c.rng.random(c.role.shape) < 0.35), ACCENT)


def paint_bush(c: Canvas, winter: bool) -> None:
    shade = c.leafy(0.35)
    for _ in range(4):
        c.ellipse(
            0.5 + c.rng.uniform(-0.25, 0.25),
            c.rng.uniform(0.3, 0.5),
            c.rng.uniform(0.22, 0.3),
            c.rng.uniform(0.3, 0.45),
            PRIMARY,
            shade,
        )
    if winter:
        c.fill((c.role == PRIMARY) & (c.y > 0.55), ACCENT, 1.0)


def paint_hedge(c: Canvas, winter: bool) -> None:
    shade = c.leafy(0.25)
    c.rect(0.02, 0.0, 0.98, 0.8, PRIMARY, shade)
    c.ellipse(0.5, 0.8, 0.48, 0.18, PRIMARY, shade)
    if winter:
        c.fill((c.role == PRIMARY) & (c.y > 0.72), ACCENT, 1.0)


# --- street furniture -----------------------------------------------------------------------------------


def paint_utility_pole(c: Canvas, winter: bool) -> None:
    c.rect(0.46, 0.0, 0.54, 1.0, PRIMARY, 0.9)
    c.rect(0.05, 0.86, 0.95, 0.9, PRIMARY, 0.8)
    for x in (0.12, 0.35, 0.65, 0.88):
        c.rect(x - 0.02, 0.9, x + 0.02, 0.93, ACCENT)


def paint_street_lamp(c: Canvas, winter: bool) -> None:
    c.rect(0.12, 0.0, 0.2, 0.97, PRIMARY, 0.9)
    c.rect(0.12, 0.93, 0.8, 0.97, PRIMARY, 0.85)
    c.rect(0.62, 0.88, 0.92, 0.94, LIGHT, 1.0)


# --- vehicles (rear views) ------------------------------------------------------------------------------


def _car_rear(
    c: Canvas,
    *,
    body_top: float,
    cabin_inset: float,
    roof_inset: float,
    window: float,
    lights: str,
    plate: bool = True,
    spare: bool = False,
) -> None:
    """Rear view: wheels, body, cabin with rear window, lights, bumper, plate."""
    c.rect(0.06, 0.0, 0.24, 0.18, DARK, 0.5)
    c.rect(0.76, 0.0, 0.94, 0.18, DARK, 0.5)
    c.rect(0.02, 0.1, 0.98, body_top, PRIMARY, 1.0)
    c.rect(0.02, 0.1, 0.98, 0.2, SECONDARY, 0.7)  # bumper
    c.polygon(
        [(cabin_inset, body_top), (1 - cabin_inset, body_top), (1 - roof_inset, 1.0), (roof_inset, 1.0)],
        PRIMARY,
        0.92,
    )
    pad = 0.05
    c.polygon(
        [
            (cabin_inset + pad, body_top + 0.03),
            (1 - cabin_inset - pad, body_top + 0.03),
            (1 - roof_inset - pad * 0.6, body_top + 0.03 + window),
            (roof_inset + pad * 0.6, body_top + 0.03 + window),
        ],
        DARK,
        0.9,
    )
    light_h = body_top - 0.22
    if lights == "wide":
        c.rect(0.04, light_h, 0.28, light_h + 0.08, LIGHT)
        c.rect(0.72, light_h, 0.96, light_h + 0.08, LIGHT)
    else:  # tall lights of boxy vehicles
        c.rect(0.03, light_h - 0.12, 0.1, body_top - 0.02, LIGHT)
        c.rect(0.9, light_h - 0.12, 0.97, body_top - 0.02, LIGHT)
    if plate:
        c.rect(0.4, 0.22, 0.6, 0.3, ACCENT)
    if spare:
        c.ellipse(0.5, body_top - 0.12, 0.14, 0.12, DARK, 0.6)
        c.ellipse(0.5, body_top - 0.12, 0.06, 0.05, SECONDARY, 0.9)


def paint_sedan(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.55, cabin_inset=0.1, roof_inset=0.24, window=0.3, lights="wide")


def paint_hatchback(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.5, cabin_inset=0.08, roof_inset=0.16, window=0.36, lights="tall")


def paint_suv(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.55, cabin_inset=0.06, roof_inset=0.1, window=0.3, lights="tall")
    c.rect(0.1, 0.97, 0.9, 1.0, SECONDARY, 0.6)  # roof rails


def paint_van(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.42, cabin_inset=0.03, roof_inset=0.05, window=0.25, lights="tall")
    c.rect(0.495, 0.2, 0.505, 0.97, SECONDARY, 0.6)  # split rear doors


def paint_pickup(c: Canvas, winter: bool) -> None:
    """Low tailgate in front of a narrow cab with a small window."""
    c.rect(0.06, 0.0, 0.24, 0.2, DARK, 0.5)
    c.rect(0.76, 0.0, 0.94, 0.2, DARK, 0.5)
    c.rect(0.18, 0.5, 0.82, 1.0, PRIMARY, 0.85)
    c.rect(0.26, 0.72, 0.74, 0.92, DARK, 0.9)
    c.rect(0.02, 0.12, 0.98, 0.56, PRIMARY, 1.0)
    c.rect(0.02, 0.12, 0.98, 0.2, SECONDARY, 0.6)
    c.rect(0.05, 0.52, 0.95, 0.56, SECONDARY, 0.8)  # tailgate lip
    c.rect(0.03, 0.3, 0.09, 0.5, LIGHT)
    c.rect(0.91, 0.3, 0.97, 0.5, LIGHT)
    c.rect(0.4, 0.22, 0.6, 0.3, ACCENT)


def paint_sports_car(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.6, cabin_inset=0.2, roof_inset=0.32, window=0.22, lights="wide")
    c.rect(0.3, 0.1, 0.7, 0.16, DARK, 0.4)  # diffuser
    c.rect(0.1, 0.62, 0.9, 0.66, SECONDARY, 0.5)  # spoiler


def paint_minibus(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.35, cabin_inset=0.02, roof_inset=0.03, window=0.45, lights="tall")
    c.rect(0.02, 0.88, 0.98, 0.92, ACCENT, 0.9)  # livery stripe


def paint_jeep(c: Canvas, winter: bool) -> None:
    _car_rear(c, body_top=0.6, cabin_inset=0.05, roof_inset=0.07, window=0.22, lights="tall", spare=True)


# --- animals (side views, head to the left) ----------------------------------------------------------------


def _quadruped(
    c: Canvas,
    *,
    body: tuple[float, float, float, float],
    neck: float,
    head: tuple[float, float],
    tail: bool = True,
) -> None:
    cx, cy, rx, ry = body
    for x in (cx - rx * 0.7, cx - rx * 0.45, cx + rx * 0.5, cx + rx * 0.75):
        c.rect(x - 0.045, 0.0, x + 0.045, cy - ry * 0.3, PRIMARY, 0.8)
        c.rect(x - 0.045, 0.0, x + 0.045, 0.04, DARK)
    c.ellipse(cx, cy, rx, ry, PRIMARY, 1.0 + 0.15 * (c.y - cy))
    hx, hy = head
    c.line(cx - rx * 0.7, cy + ry * 0.3, hx + 0.04, hy - 0.02, neck, PRIMARY, 0.95)
    c.ellipse(hx, hy, 0.1, 0.075, PRIMARY, 1.0)
    c.ellipse(hx - 0.08, hy - 0.025, 0.05, 0.04, SECONDARY, 0.9)  # muzzle
    c.ellipse(hx + 0.01, hy + 0.015, 0.012, 0.012, DARK)  # eye
    if tail:
        c.line(cx + rx * 0.95, cy + ry * 0.3, cx + rx * 1.05, cy - ry * 0.4, 0.025, SECONDARY)


def paint_deer(c: Canvas, winter: bool) -> None:
    _quadruped(c, body=(0.55, 0.5, 0.3, 0.12), neck=0.07, head=(0.16, 0.78))
    c.ellipse(0.8, 0.5, 0.05, 0.07, ACCENT)  # white rump
    for side in (-1, 1):
        c.line(0.17, 0.83, 0.17 + 0.06 * side, 0.97, 0.02, TERTIARY)
        c.line(0.17 + 0.03 * side, 0.9, 0.17 + 0.1 * side, 0.93, 0.018, TERTIARY)


def paint_cow(c: Canvas, winter: bool) -> None:
    _quadruped(c, body=(0.55, 0.55, 0.36, 0.2), neck=0.14, head=(0.12, 0.62))
    for _ in range(4):  # coat patches
        c.fill(
            (c.role == PRIMARY)
            & (
                (c.x - c.rng.uniform(0.3, 0.8)) ** 2 / 0.01 + (c.y - c.rng.uniform(0.45, 0.7)) ** 2 / 0.005
                <= 1
            ),
            SECONDARY,
            0.95,
        )
    c.line(0.12, 0.68, 0.05, 0.74, 0.02, ACCENT)  # horns


def paint_dog(c: Canvas, winter: bool) -> None:
    _quadruped(c, body=(0.55, 0.52, 0.3, 0.16), neck=0.12, head=(0.16, 0.75))
    c.polygon([(0.17, 0.78), (0.24, 0.78), (0.22, 0.92)], SECONDARY)  # ear
    c.line(0.84, 0.6, 0.97, 0.8, 0.05, PRIMARY)  # raised tail


def paint_horse(c: Canvas, winter: bool) -> None:
    _quadruped(c, body=(0.55, 0.55, 0.32, 0.15), neck=0.12, head=(0.12, 0.85))
    c.line(0.23, 0.7, 0.17, 0.9, 0.04, SECONDARY)  # mane
    c.line(0.87, 0.58, 0.92, 0.25, 0.06, SECONDARY)  # tail


def paint_moose(c: Canvas, winter: bool) -> None:
    _quadruped(c, body=(0.55, 0.55, 0.3, 0.16), neck=0.12, head=(0.13, 0.7))
    c.rect(0.3, 0.64, 0.45, 0.74, PRIMARY)  # shoulder hump
    c.ellipse(0.2, 0.9, 0.12, 0.05, TERTIARY)  # palmate antlers
    c.line(0.13, 0.55, 0.13, 0.63, 0.03, PRIMARY)  # bell


def paint_sheep(c: Canvas, winter: bool) -> None:
    _quadruped(c, body=(0.55, 0.55, 0.33, 0.24), neck=0.1, head=(0.14, 0.62), tail=False)
    c.fill((c.role == PRIMARY) & (c.y > 0.35) & (c.x > 0.22), PRIMARY, c.leafy(0.4))  # fleece texture
    c.ellipse(0.12, 0.62, 0.07, 0.06, SECONDARY)


# --- real-car test obstacles ----------------------------------------------------------------------------


def _person(c: Canvas, stride: float) -> None:
    c.polygon(
        [(0.5, 0.5), (0.5 - 0.08 - stride, 0.0), (0.5 - 0.0 - stride * 0.5, 0.0), (0.5, 0.4)], SECONDARY
    )
    c.polygon([(0.5, 0.5), (0.5 + 0.08 + stride, 0.0), (0.5 + stride * 0.5, 0.0), (0.5, 0.4)], SECONDARY)
    c.rect(0.3, 0.45, 0.7, 0.8, PRIMARY, 1.0 - 0.3 * np.abs(c.x - 0.5))
    c.line(0.3, 0.78, 0.18, 0.48, 0.1, PRIMARY, 0.9)
    c.line(0.7, 0.78, 0.82, 0.48, 0.1, PRIMARY, 0.9)
    c.ellipse(0.17, 0.46, 0.05, 0.04, TERTIARY)
    c.ellipse(0.83, 0.46, 0.05, 0.04, TERTIARY)
    c.ellipse(0.5, 0.89, 0.12, 0.09, TERTIARY)
    c.ellipse(0.5, 0.94, 0.12, 0.05, DARK)  # hair
    c.rect(0.36, 0.0, 0.46, 0.03, DARK)
    c.rect(0.54, 0.0, 0.64, 0.03, DARK)


def paint_pedestrian_standing(c: Canvas, winter: bool) -> None:
    _person(c, 0.0)


def paint_pedestrian_walking(c: Canvas, winter: bool) -> None:
    _person(c, 0.12)


def paint_cone(c: Canvas, winter: bool) -> None:
    c.rect(0.0, 0.0, 1.0, 0.08, DARK, 0.8)
    c.polygon([(0.12, 0.08), (0.88, 0.08), (0.56, 1.0), (0.44, 1.0)], PRIMARY, 1.0 - 0.3 * np.abs(c.x - 0.5))
    c.fill((c.role == PRIMARY) & (((c.y > 0.35) & (c.y < 0.47)) | ((c.y > 0.65) & (c.y < 0.75))), ACCENT)


def paint_barrier_board(c: Canvas, winter: bool) -> None:
    """Striped board on two A-frame legs."""
    for x in (0.12, 0.88):
        c.polygon([(x - 0.08, 0.0), (x - 0.05, 0.0), (x, 0.9), (x - 0.01, 0.9)], SECONDARY)
        c.polygon([(x + 0.05, 0.0), (x + 0.08, 0.0), (x + 0.01, 0.9), (x, 0.9)], SECONDARY)
    band = (c.y > 0.55) & (c.y < 0.9) & (c.x > 0.02) & (c.x < 0.98)
    stripes = ((c.x + c.y) * 6).astype(int) % 2 == 0
    c.fill(band & stripes, PRIMARY)
    c.fill(band & ~stripes, ACCENT)


def paint_jersey_barrier(c: Canvas, winter: bool) -> None:
    """Water-filled plastic barrier, solid colour with a white band."""
    c.polygon(
        [(0.0, 0.0), (1.0, 0.0), (0.94, 0.6), (0.88, 1.0), (0.12, 1.0), (0.06, 0.6)],
        PRIMARY,
        1.0 - 0.15 * c.y,
    )
    c.rect(0.04, 0.45, 0.96, 0.6, ACCENT)


def paint_chair(c: Canvas, winter: bool) -> None:
    for x in (0.12, 0.82):
        c.rect(x, 0.0, x + 0.07, 0.48, SECONDARY, 0.8)
    c.rect(0.06, 0.44, 0.94, 0.54, PRIMARY, 1.0)
    c.rect(0.12, 0.54, 0.2, 1.0, PRIMARY, 0.9)
    c.rect(0.8, 0.54, 0.88, 1.0, PRIMARY, 0.9)
    c.rect(0.12, 0.72, 0.88, 0.98, PRIMARY, 0.85)


def paint_toy_house(c: Canvas, winter: bool) -> None:
    c.rect(0.1, 0.0, 0.9, 0.6, PRIMARY, 1.0)
    c.polygon([(0.0, 0.58), (1.0, 0.58), (0.5, 1.0)], TERTIARY, 0.9)
    c.rect(0.42, 0.0, 0.58, 0.35, SECONDARY)
    c.rect(0.17, 0.3, 0.33, 0.46, DARK)
    c.rect(0.67, 0.3, 0.83, 0.46, DARK)
    c.rect(0.7, 0.78, 0.8, 0.95, SECONDARY)  # chimney
    if winter:
        c.fill((c.role == TERTIARY) & (c.y > 0.8), ACCENT)


def render_sprite(painter: Painter, size: int, seed: int, winter: bool) -> tuple[np.ndarray, np.ndarray]:
    """Paint one sprite variant; returns (role, shade) arrays of shape (size, size)."""
    canvas = Canvas(size, np.random.default_rng(seed))
    painter(canvas, winter)
    return canvas.role, canvas.shade
