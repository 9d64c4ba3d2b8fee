"""Recorded expert frames and their cached features.

`RolloutSet` holds what a world recorded (frames, the expert's action labels, maneuver, scenario, episode
seed). `FeatureSet` is the same samples after a featurizer: training epochs, replay evaluation and
replay campaigns read it instead of re-running the foundation model. `featurize_rollouts` builds a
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


def _check_lengths(name: str, n: int, **arrays: Any) -> None:
    for key, value in arrays.items():
        if len(value) != n:
            raise ValueError(f"{name}.{key} must have {n} entries (one per sample), got {len(value)}")


@dataclass
class RolloutSet:
    """N recorded frames with the privileged expert's labels."""

    frames: np.ndarray  # (N, H, W, 3) uint8
    actions: np.ndarray  # (N, 2) float32: expert curvature (1/m), target speed (m/s)
    maneuvers: np.ndarray  # (N,) str: lane_stable / avoidance / recovery
    scenarios: np.ndarray  # (N,) str: scenario code
    episodes: np.ndarray  # (N,) int64: reset seed of the episode the frame belongs to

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

    def subset(self, index: np.ndarray) -> RolloutSet:
        return RolloutSet(
            self.frames[index],
            self.actions[index],
            self.maneuvers[index],
            self.scenarios[index],
            self.episodes[index],
        )

    @classmethod
    def concatenate(cls, parts: list[RolloutSet]) -> RolloutSet:
        if not parts:
            raise ValueError("parts must hold at least one RolloutSet")
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in _ROLLOUT_FIELDS))

    def fingerprint(self) -> str:
        """Content hash: feature caches are keyed by it, so edited data never reads stale features."""
        digest = hashlib.blake2b(digest_size=16)
        for name in _ROLLOUT_FIELDS:
            array = getattr(self, name)
            payload = "\0".join(array.tolist()).encode() if array.dtype.kind == "U" else array.tobytes()
            digest.update(f"{name}{array.shape}".encode() + payload)
        return digest.hexdigest()

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, **{name: getattr(self, name) for name in _ROLLOUT_FIELDS})

    @classmethod
    def load(cls, path: str | Path) -> RolloutSet:
        with np.load(path) as data:
            return cls(*(data[name] for name in _ROLLOUT_FIELDS))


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
        return FeatureSet(
            self.features[torch.as_tensor(index)],
            self.actions[torch.as_tensor(index)],
            self.maneuvers[index],
            self.scenarios[index],
            self.episodes[index],
            self.text_aligned,
            self.featurizer,
            self.frame_size,
        )

    @classmethod
    def concatenate(cls, parts: list[FeatureSet]) -> FeatureSet:
        """Samples of several sets made by the same featurizer (e.g. DAgger rounds) as one set."""
        if not parts or any(p.featurizer != parts[0].featurizer for p in parts):
            raise ValueError("parts must be one or more FeatureSets made by the same featurizer config")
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
    )
    if cache_path is not None:
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        # Write then rename: a concurrent reader never sees half a cache file.
        partial = cache_path.with_suffix(".partial")
        result.save(partial)
        partial.replace(cache_path)
    return result
