"""Expert rollouts on disk: collection with start perturbations and noise injection, sharded reading.

Collection follows the guided-policy-learning recipe of the paper's lineage: each episode starts
perturbed (uniform +-1 m lateral, +-0.04 rad heading by default) and, in a fraction of the episodes, the
executed curvature is the expert's plus Ornstein-Uhlenbeck noise, so the data shows the car drifting
and the expert's labels for recovering. The label stored is always the expert's action for the state
the frame shows.

On-disk format (`FORMAT`, version `VERSION`): a directory with
- `meta.json`: {"format", "version", "classes", "maneuvers", "failures", "scenarios" (codes; the
  `scenario` field indexes this list), "camera" {height, width, hfov_deg, ...}, "control_hz",
  "horizon_s", "collect" (the CollectConfig), "seed", "fields" {name: {"dtype", "shape", "doc"}},
  "shards" [{"file", "samples"}], "samples", "episodes"};
- `shard-00000.npz`, ...: one array per field, all with the same leading sample axis. Samples are
  time-ordered within an episode; an episode may span two shards.
Fields are listed in `FIELDS`. Shards load one at a time (`RolloutDataset.iter_shards`), so a dataset
streams in bounded memory.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from da_engine.world.env import DriveWorld
from da_engine.world.expert import MANEUVERS
from da_engine.world.failures import FAILURES
from da_engine.world.labels import CLASSES
from da_engine.world.scenario import Scenario, as_scenario

FORMAT = "driveworld-rollouts"
VERSION = 1
# name -> (dtype, per-sample shape ("H", "W" stand for the frame size), meaning)
FIELDS: dict[str, tuple[str, tuple[Any, ...], str]] = {
    "rgb": ("uint8", ("H", "W", 3), "camera frame the action was taken from"),
    "labels": ("uint8", ("H", "W"), "semantic label map (ids into classes); only if collected with labels"),
    "action": ("float32", (2,), "expert label: curvature [1/m], target speed [m/s]"),
    "executed": ("float32", (2,), "action actually applied (expert + injected noise)"),
    "maneuver": ("uint8", (), "index into maneuvers, for the state of the frame"),
    "failure": ("uint8", (), "index into failures: the failure this step caused (0 = none)"),
    "scenario": ("uint16", (), "index into scenarios"),
    "seed": ("int64", (), "episode seed (rebuilds the episode's world)"),
    "episode": ("int32", (), "episode index within the dataset"),
    "step": ("int32", (), "step within the episode"),
    "ego": ("float32", (6,), "x, y, heading, speed, lateral offset, heading error of the frame's state"),
}


@dataclass(frozen=True)
class CollectConfig:
    """How expert rollouts are collected."""

    episodes: int = 64
    num_envs: int = 16
    horizon_s: float = 20.0
    height: int = 96
    width: int = 160
    start_lateral_m: float = 1.0
    start_heading_rad: float = 0.04
    noise_fraction: float = 0.5  # share of episodes driven with injected curvature noise
    noise_std: float = 0.015  # stationary std of the curvature noise [1/m]
    noise_time_s: float = 1.5  # correlation time of the noise
    labels: bool = False
    shard_size: int = 2048  # samples per shard
    compress: bool = True

    def __post_init__(self) -> None:
        for name in ("episodes", "num_envs", "shard_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"CollectConfig.{name} must be a positive int, got {value!r}")
        if not 0.0 <= self.noise_fraction <= 1.0:
            raise ValueError(f"CollectConfig.noise_fraction must be in [0, 1], got {self.noise_fraction}")
        if not self.noise_std >= 0.0 or not self.noise_time_s > 0.0:
            raise ValueError("CollectConfig.noise_std must be >= 0 and noise_time_s > 0")


class _ShardWriter:
    def __init__(self, root: Path, shard_size: int, compress: bool) -> None:
        self.root, self.shard_size, self.compress = root, shard_size, compress
        self.buffer: dict[str, list[np.ndarray]] = {}
        self.count = 0
        self.shards: list[dict[str, Any]] = []

    def add(self, rows: dict[str, np.ndarray]) -> None:
        for name, value in rows.items():
            self.buffer.setdefault(name, []).append(value)
        self.count += len(next(iter(rows.values())))
        while self.count >= self.shard_size:
            self._flush(self.shard_size)

    def close(self) -> None:
        if self.count:
            self._flush(self.count)

    def _flush(self, n: int) -> None:
        arrays = {name: np.concatenate(parts) for name, parts in self.buffer.items()}
        name = f"shard-{len(self.shards):05d}.npz"
        save = np.savez_compressed if self.compress else np.savez
        save(self.root / name, **{k: v[:n] for k, v in arrays.items()})
        self.shards.append({"file": name, "samples": n})
        self.buffer = {k: [v[n:]] for k, v in arrays.items()}
        self.count -= n


def collect_rollouts(
    path: str | Path, scenarios: Sequence[Scenario | str], config: CollectConfig | None = None, seed: int = 0
) -> Path:
    """Drive the expert for `config.episodes` episodes (cycling over `scenarios`) and write a dataset."""
    config = config or CollectConfig()
    root = Path(path)
    if (root / "meta.json").exists():
        raise ValueError(f"path {root} already holds a dataset (meta.json exists)")
    root.mkdir(parents=True, exist_ok=True)
    scs = [as_scenario(sc) for sc in scenarios]
    codes = sorted({sc.code for sc in scs})
    n_env = min(config.num_envs, config.episodes)
    env = DriveWorld(
        scs,
        num_envs=n_env,
        height=config.height,
        width=config.width,
        horizon_s=config.horizon_s,
        start_lateral_m=config.start_lateral_m,
        start_heading_rad=config.start_heading_rad,
        render_labels=config.labels,
        autoreset="disabled",
    )
    dt = 1.0 / env.sim.config.control_hz
    decay = np.exp(-dt / config.noise_time_s)
    low, high = env.single_action_space.low, env.single_action_space.high
    writer = _ShardWriter(root, config.shard_size, config.compress)
    episode = 0
    for wave, first in enumerate(range(0, config.episodes, n_env)):
        count = min(n_env, config.episodes - first)
        wave_rng = np.random.default_rng([seed, wave])
        # Envs of this wave run scenarios first, first+1, ... so the dataset cycles over them.
        order = [scs[(first + i) % len(scs)] for i in range(n_env)]
        obs, info = env.reset(
            seed=[int(s) for s in wave_rng.integers(2**62, size=n_env)], options={"scenarios": order}
        )
        noisy = (wave_rng.random(n_env) < config.noise_fraction) * config.noise_std
        noise = wave_rng.normal(size=n_env) * noisy
        recording = np.arange(n_env) < count
        for _ in range(env.horizon_steps):
            label = env.expert_action()
            executed = label.copy()
            executed[:, 0] = np.clip(label[:, 0] + noise, low[0], high[0])
            rows = {
                "rgb": obs,
                "action": label,
                "executed": executed,
                "maneuver": np.asarray([MANEUVERS.index(m) for m in info["maneuver"]], dtype=np.uint8),
                "scenario": np.asarray([codes.index(c) for c in info["scenario"]], dtype=np.uint16),
                "seed": info["episode_seed"].astype(np.int64),
                "episode": (episode + np.arange(n_env)).astype(np.int32),
                "step": info["t"].astype(np.int32),
                "ego": np.stack(
                    [
                        info["ego"][k]
                        for k in ("x", "y", "heading", "speed", "lateral_offset", "heading_error")
                    ],
                    axis=1,
                ).astype(np.float32),
            }
            if config.labels:
                rows["labels"] = info["labels"]
            obs, _, terminated, truncated, info = env.step(executed)
            rows["failure"] = np.asarray([FAILURES.index(f) for f in info["failure"]], dtype=np.uint8)
            writer.add({k: v[recording] for k, v in rows.items()})
            recording &= ~(terminated | truncated)
            noise = noise * decay + noisy * np.sqrt(1 - decay**2) * wave_rng.normal(size=n_env)
            if not recording.any():
                break
        episode += count
    writer.close()
    cam = env.renderer.camera
    fields = {
        k: {
            "dtype": d,
            "shape": [config.height if x == "H" else config.width if x == "W" else x for x in shape],
            "doc": doc,
        }
        for k, (d, shape, doc) in FIELDS.items()
        if k != "labels" or config.labels
    }
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "classes": list(CLASSES),
        "maneuvers": list(MANEUVERS),
        "failures": list(FAILURES),
        "scenarios": codes,
        "camera": dataclasses.asdict(cam),
        "control_hz": env.sim.config.control_hz,
        "horizon_s": config.horizon_s,
        "collect": dataclasses.asdict(config),
        "seed": seed,
        "fields": fields,
        "shards": writer.shards,
        "samples": sum(s["samples"] for s in writer.shards),
        "episodes": episode,
    }
    (root / "meta.json").write_text(json.dumps(meta, indent=1))
    return root


class RolloutDataset:
    """Read a dataset written by `collect_rollouts`, one shard at a time."""

    def __init__(self, path: str | Path) -> None:
        self.root = Path(path)
        meta_path = self.root / "meta.json"
        if not meta_path.exists():
            raise ValueError(f"path {self.root} holds no dataset (no meta.json)")
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("format") != FORMAT or self.meta.get("version") != VERSION:
            raise ValueError(
                f"{meta_path}: format must be {FORMAT!r} version {VERSION}, got "
                f"{self.meta.get('format')!r} version {self.meta.get('version')}"
            )
        self.scenarios = [Scenario.from_code(c) for c in self.meta["scenarios"]]

    def __len__(self) -> int:
        return int(self.meta["samples"])

    @property
    def num_shards(self) -> int:
        return len(self.meta["shards"])

    def load_shard(self, index: int) -> dict[str, np.ndarray]:
        if not 0 <= index < self.num_shards:
            raise ValueError(f"shard index must be in [0, {self.num_shards}), got {index}")
        with np.load(self.root / self.meta["shards"][index]["file"]) as data:
            return {k: data[k] for k in data.files}

    def iter_shards(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(self.num_shards):
            yield self.load_shard(i)

    def iter_batches(
        self, batch_size: int, shuffle: bool = False, seed: int = 0
    ) -> Iterator[dict[str, np.ndarray]]:
        """Batches of samples; with shuffle, shard order and samples within each shard are shuffled."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        rng = np.random.default_rng(seed)
        order = rng.permutation(self.num_shards) if shuffle else range(self.num_shards)
        for i in order:
            shard = self.load_shard(int(i))
            n = len(shard["step"])
            idx = rng.permutation(n) if shuffle else np.arange(n)
            for start in range(0, n, batch_size):
                sel = idx[start : start + batch_size]
                yield {k: v[sel] for k, v in shard.items()}
