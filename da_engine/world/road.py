"""Procedural roads: a centreline from a curvature profile, sampled every `ds` metres.

The curvature profile alternates straights and constant-curvature arcs joined by linear ramps
(clothoids), so heading is continuous and curvature never jumps - the expert can follow it exactly and
a camera sees smooth bends. Coordinates are metres in a world frame with the road starting at the
origin heading along +x; the lateral offset `d` is positive to the left of the centreline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from da_engine.world.batching import Batched


@dataclass(frozen=True)
class RoadProfile:
    """Random road shape of one scene type."""

    max_curvature: float  # 1/m; radius 1/max_curvature is the sharpest bend
    min_curvature: float  # 1/m; bends are at least this sharp (else it is a straight)
    segment_m: tuple[float, float]  # length of a straight or an arc
    transition_m: float  # length of the curvature ramps between segments
    straight_prob: float
    lane_width_m: tuple[float, float]


ROAD_PROFILES: dict[str, RoadProfile] = {
    "rural": RoadProfile(1 / 80, 1 / 400, (40.0, 130.0), 25.0, 0.35, (3.3, 3.8)),
    "urban": RoadProfile(1 / 110, 1 / 400, (50.0, 160.0), 25.0, 0.5, (3.2, 3.6)),
}


def curvature_profile(
    rng: np.random.Generator, length_m: float, ds: float, profile: RoadProfile
) -> np.ndarray:
    """Curvature at s = 0, ds, 2 ds, ... up to `length_m` (the first 30 m are straight for a calm start)."""
    n = int(np.ceil(length_m / ds)) + 1
    knots_s, knots_k = [0.0, 30.0], [0.0, 0.0]
    while knots_s[-1] < length_m:
        if rng.random() < profile.straight_prob:
            k = 0.0
        else:
            k = rng.uniform(profile.min_curvature, profile.max_curvature) * rng.choice((-1.0, 1.0))
        start = knots_s[-1] + profile.transition_m
        knots_s += [start, start + rng.uniform(*profile.segment_m)]
        knots_k += [k, k]
    return np.interp(np.arange(n) * ds, knots_s, knots_k)


def integrate_centreline(kappa: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading and position from curvature by trapezoidal / midpoint integration."""
    heading = np.concatenate(([0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)))
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate(([0.0], np.cumsum(np.cos(mid) * ds)))
    y = np.concatenate(([0.0], np.cumsum(np.sin(mid) * ds)))
    return x, y, heading


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclass
class Road(Batched):
    """Centrelines of a batch of roads, all sampled at the same `ds` and length (M samples)."""

    ds: float
    x: np.ndarray  # (B, M)
    y: np.ndarray
    heading: np.ndarray
    kappa: np.ndarray
    lane_width: np.ndarray  # (B,) the road has two lanes; the ego drives in the right one

    @property
    def half_width(self) -> np.ndarray:
        """Half the paved width of the two lanes (the off-lane failure line)."""
        return self.lane_width

    @property
    def length_m(self) -> float:
        return (self.x.shape[1] - 1) * self.ds

    def at(self, s: np.ndarray, env: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """(x, y, heading, kappa) at arc lengths s (B, ...) of all envs or of envs `env`, interpolated."""
        rows = np.arange(self.x.shape[0]) if env is None else np.asarray(env)
        s = np.asarray(s, dtype=np.float64)
        pos = np.clip(s / self.ds, 0.0, self.x.shape[1] - 1.000001)
        i = pos.astype(np.int64)
        w = pos - i
        b = rows.reshape(rows.shape + (1,) * (s.ndim - 1))
        out = []
        for arr in (self.x, self.y, self.heading, self.kappa):
            out.append(arr[b, i] * (1 - w) + arr[b, i + 1] * w)
        return tuple(out)

    def offset_point(
        self, s: np.ndarray, d: np.ndarray, env: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """World (x, y) of road coordinates (s, d) and the road heading there."""
        x, y, h, _ = self.at(s, env)
        return x - np.sin(h) * d, y + np.cos(h) * d, h

    def project(
        self, x: np.ndarray, y: np.ndarray, s_guess: np.ndarray, window_m: float = 15.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Road coordinates of world points (one per env) near arc length `s_guess`: (s, d, road heading).

        Searches the samples within `window_m` of the guess, then projects onto the nearest segment, so
        the cost is independent of road length. Callers keep `s_guess` from the previous step.
        """
        n_env, m = self.x.shape
        half = int(np.ceil(window_m / self.ds))
        centre = np.clip(np.rint(np.asarray(s_guess) / self.ds).astype(np.int64), 0, m - 1)
        idx = np.clip(centre[:, None] + np.arange(-half, half + 1)[None, :], 0, m - 2)
        rows = np.arange(n_env)[:, None]
        dist2 = (self.x[rows, idx] - x[:, None]) ** 2 + (self.y[rows, idx] - y[:, None]) ** 2
        i = idx[np.arange(n_env), np.argmin(dist2, axis=1)]
        # The nearest sample's two segments: keep the one whose projection falls inside it.
        i = np.where(self._along(i, x, y) < 0.0, np.maximum(i - 1, 0), i)
        t = np.clip(self._along(i, x, y) / self.ds, 0.0, 1.0)
        env = np.arange(n_env)
        px = self.x[env, i] + t * (self.x[env, i + 1] - self.x[env, i])
        py = self.y[env, i] + t * (self.y[env, i + 1] - self.y[env, i])
        heading = self.heading[env, i] + t * (self.heading[env, i + 1] - self.heading[env, i])
        d = -(x - px) * np.sin(heading) + (y - py) * np.cos(heading)
        return (i + t) * self.ds, d, heading

    def _along(self, i: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        env = np.arange(self.x.shape[0])
        tx = self.x[env, i + 1] - self.x[env, i]
        ty = self.y[env, i + 1] - self.y[env, i]
        return ((x - self.x[env, i]) * tx + (y - self.y[env, i]) * ty) / self.ds


def generate_road(rng: np.random.Generator, scene: str, length_m: float, ds: float) -> dict[str, np.ndarray]:
    """One road's arrays (unbatched): x, y, heading, kappa (M,) and lane_width ()."""
    profile = ROAD_PROFILES[scene]
    kappa = curvature_profile(rng, length_m, ds, profile)
    x, y, heading = integrate_centreline(kappa, ds)
    return {
        "x": x,
        "y": y,
        "heading": heading,
        "kappa": kappa,
        "lane_width": np.asarray(rng.uniform(*profile.lane_width_m)),
    }
