"""Recorded expert frames and their cached features.

`RolloutSet` holds what a world recorded (frames, the expert's action labels, maneuver, scenario, episode
seed, and optionally where obstacles are: the share of each 8x8-pixel cell the label map gives to an
obstacle class, the target of the policy's auxiliary obstacle loss). `FeatureSet` is the same samples
after a featurizer: training epochs, replay evaluation and replay campaigns read it instead of re-running
the foundation model. `featurize_rollouts` builds a
FeatureSet once per (featurizer config, rollouts) and keeps it on disk (fp16 for FM features, uint8 for
pixels) so later runs load it in seconds.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from da_engine.policy.featurizers import Featurizer

OBSTACLE_CELL_PX = 8  # side of the frame cells that `obstacle_cover` describes


def _check_lengths(name: str, n: int, **arrays: Any) -> None:
    for key, value in arrays.items():
        if value is not None and len(value) != n:
            raise ValueError(f"{name}.{key} must have {n} entries (one per sample), got {len(value)}")


@dataclass
class RolloutSet:
    """N recorded frames with the privileged expert's labels."""

    frames: np.ndarray  # (N, H, W, 3) uint8
    actions: np.ndarray  # (N, 2) float32: expert curvature (1/m), target speed (m/s)
    maneuvers: np.ndarray  # (N,) str: lane_stable / avoidance / recovery
    scenarios: np.ndarray  # (N,) str: scenario code
    episodes: np.ndarray  # (N,) int64: reset seed of the episode the frame belongs to
    # (N, H/8, W/8) uint8: 255 x the share of each 8x8-pixel cell labelled as an obstacle, when recorded
    obstacle_cover: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.frames.dtype != np.uint8 or self.frames.ndim != 4 or self.frames.shape[-1] != 3:
            raise ValueError(
                f"frames must be uint8 (N, H, W, 3), got {self.frames.dtype} {self.frames.shape}"
            )
        if self.actions.shape != (len(self.frames), 2):
            raise ValueError(f"actions must have shape ({len(self.frames)}, 2), got {self.actions.shape}")
        _check_lengths(
            "RolloutSet",
            len(self.frames),
            maneuvers=self.maneuvers,
            scenarios=self.scenarios,
            episodes=self.episodes,
            obstacle_cover=self.obstacle_cover,
        )
        height, width = self.frame_size
        cells = (height // OBSTACLE_CELL_PX, width // OBSTACLE_CELL_PX)
        if self.obstacle_cover is not None and self.obstacle_cover.shape[1:] != cells:
            raise ValueError(
                f"obstacle_cover must be (N, {cells[0]}, {cells[1]}) (8-px cells of the frame), "
                f"got {self.obstacle_cover.shape}"
            )
        self.actions = self.actions.astype(np.float32, copy=False)
        self.maneuvers = self.maneuvers.astype(str)
        self.scenarios = self.scenarios.astype(str)
        self.episodes = self.episodes.astype(np.int64)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def frame_size(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    def _fields(self) -> dict[str, np.ndarray]:
        """The arrays held; ``obstacle_cover`` only when recorded (so sets without it hash as before)."""
        fields = {name: getattr(self, name) for name in _ROLLOUT_FIELDS}
        if self.obstacle_cover is not None:
            fields["obstacle_cover"] = self.obstacle_cover
        return fields

    def subset(self, index: np.ndarray) -> RolloutSet:
        return RolloutSet(**{name: array[index] for name, array in self._fields().items()})

    @classmethod
    def concatenate(cls, parts: list[RolloutSet]) -> RolloutSet:
        if not parts or len({p.obstacle_cover is None for p in parts}) > 1:
            raise ValueError("parts must be one or more RolloutSets, all with obstacle_cover or all without")
        names = parts[0]._fields()
        return cls(**{name: np.concatenate([p._fields()[name] for p in parts]) for name in names})

    def fingerprint(self) -> str:
        """Content hash: feature caches are keyed by it, so edited data never reads stale features."""
        digest = hashlib.blake2b(digest_size=16)
        for name, array in self._fields().items():
            payload = "\0".join(array.tolist()).encode() if array.dtype.kind == "U" else array.tobytes()
            digest.update(f"{name}{array.shape}".encode() + payload)
        return digest.hexdigest()

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, **self._fields())

    @classmethod
    def load(cls, path: str | Path) -> RolloutSet:
        with np.load(path) as data:
            return cls(**{name: data[name] for name in data.files})


_ROLLOUT_FIELDS = ("frames", "actions", "maneuvers", "scenarios", "episodes")


@dataclass
class FeatureSet:
    """Featurized samples: the policy's input grid with the labels of the frames it came from."""

    features: torch.Tensor  # (N, H', W', D) in the featurizer's cache dtype
    actions: torch.Tensor  # (N, 2) float32
    maneuvers: np.ndarray  # (N,) str
    scenarios: np.ndarray  # (N,) str
    episodes: np.ndarray  # (N,) int64
    text_aligned: bool
    featurizer: dict[str, Any]  # featurizer.to_config()
    frame_size: tuple[int, int]
    obstacle_cover: torch.Tensor | None = None  # (N, H/8, W/8) uint8, as RolloutSet.obstacle_cover

    def __post_init__(self) -> None:
        if self.features.ndim != 4:
            raise ValueError(f"features must be (N, H', W', D), got shape {tuple(self.features.shape)}")
        _check_lengths(
            "FeatureSet",
            len(self.features),
            actions=self.actions,
            maneuvers=self.maneuvers,
            scenarios=self.scenarios,
            episodes=self.episodes,
            obstacle_cover=self.obstacle_cover,
        )

    def __len__(self) -> int:
        return len(self.features)

    @property
    def grid(self) -> tuple[int, int]:
        return int(self.features.shape[1]), int(self.features.shape[2])

    @property
    def dim(self) -> int:
        return int(self.features.shape[3])

    def subset(self, index: np.ndarray) -> FeatureSet:
        rows = torch.as_tensor(index)
        return FeatureSet(
            self.features[rows],
            self.actions[rows],
            self.maneuvers[index],
            self.scenarios[index],
            self.episodes[index],
            self.text_aligned,
            self.featurizer,
            self.frame_size,
            None if self.obstacle_cover is None else self.obstacle_cover[rows],
        )

    @classmethod
    def concatenate(cls, parts: list[FeatureSet]) -> FeatureSet:
        """Samples of several sets made by the same featurizer (e.g. DAgger rounds) as one set."""
        if not parts or any(p.featurizer != parts[0].featurizer for p in parts):
            raise ValueError("parts must be one or more FeatureSets made by the same featurizer config")
        covers = [p.obstacle_cover for p in parts]
        if len({c is None for c in covers}) > 1:
            raise ValueError("parts must all have obstacle_cover or all be without")
        first = parts[0]
        return cls(
            torch.cat([p.features for p in parts]),
            torch.cat([p.actions for p in parts]),
            np.concatenate([p.maneuvers for p in parts]),
            np.concatenate([p.scenarios for p in parts]),
            np.concatenate([p.episodes for p in parts]),
            first.text_aligned,
            first.featurizer,
            first.frame_size,
            None if covers[0] is None else torch.cat([c for c in covers if c is not None]),
        )

    def save(self, path: str | Path) -> None:
        meta = {
            "maneuvers": self.maneuvers.tolist(),
            "scenarios": self.scenarios.tolist(),
            "text_aligned": self.text_aligned,
            "featurizer": self.featurizer,
            "frame_size": list(self.frame_size),
        }
        tensors = {
            "features": self.features.contiguous(),
            "actions": self.actions.contiguous(),
            "episodes": torch.from_numpy(self.episodes),
        }
        if self.obstacle_cover is not None:
            tensors["obstacle_cover"] = self.obstacle_cover.contiguous()
        save_file(tensors, str(path), metadata={"meta": json.dumps(meta)})

    @classmethod
    def load(cls, path: str | Path) -> FeatureSet:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as handle:
            meta = json.loads(handle.metadata()["meta"])
        tensors = load_file(str(path))
        return cls(
            tensors["features"],
            tensors["actions"],
            np.asarray(meta["maneuvers"], dtype=str),
            np.asarray(meta["scenarios"], dtype=str),
            tensors["episodes"].numpy(),
            bool(meta["text_aligned"]),
            meta["featurizer"],
            tuple(meta["frame_size"]),
            tensors.get("obstacle_cover"),
        )


def featurize_rollouts(
    featurizer: Featurizer,
    rollouts: RolloutSet,
    cache_dir: str | Path | None = None,
    batch_size: int = 64,
) -> FeatureSet:
    """Run the featurizer over every frame once; with ``cache_dir``, reuse an earlier run's result."""
    config = featurizer.to_config()
    cache_path = None
    if cache_dir is not None:
        key = hashlib.sha256(json.dumps(config, sort_keys=True).encode() + rollouts.fingerprint().encode())
        cache_path = Path(cache_dir) / f"features-{key.hexdigest()[:24]}.safetensors"
        if cache_path.exists():
            return FeatureSet.load(cache_path)
    features = featurizer.featurize(rollouts.frames, batch_size=batch_size)
    result = FeatureSet(
        features,
        torch.from_numpy(rollouts.actions.copy()),
        rollouts.maneuvers,
        rollouts.scenarios,
        rollouts.episodes,
        featurizer.text_aligned,
        config,
        rollouts.frame_size,
        None if rollouts.obstacle_cover is None else torch.from_numpy(rollouts.obstacle_cover.copy()),
    )
    if cache_path is not None:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        # Write then rename: a concurrent reader never sees half a cache file.
        partial = cache_path.with_suffix(".partial")
        result.save(partial)
        partial.replace(cache_path)
    return result
