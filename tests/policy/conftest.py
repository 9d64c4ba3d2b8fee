"""Tiny stand-ins for the world, featurizers and policies: they test our loops, not the real parts."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

from da_engine.policy.featurizers import Featurizer, as_frames


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@dataclass
class ScriptedEnv:
    """A vector env whose failures are scripted: env i reports ``failures[i] = (step, reason)``.

    Frames encode the step count in their red channel so featurizers see a changing input. Like a
    gymnasium autoreset env, a failed env keeps stepping and (if ``refail``) keeps reporting failures,
    which evaluation must ignore after the first one.
    """

    num_envs: int
    failures: dict[int, tuple[int, str]] = field(default_factory=dict)
    truncate_at: dict[int, int] = field(default_factory=dict)
    avoidance_from: int = 10**9  # maneuver switches from lane_stable to avoidance at this step
    frame_size: tuple[int, int] = (8, 8)
    refail: bool = True
    obs_as_dict: bool = False  # DriveWorld returns the frame array; the contract a {"rgb": ...} dict
    single_action_space: gym.spaces.Box = field(
        default_factory=lambda: gym.spaces.Box(np.array([-0.2, 0.0]), np.array([0.2, 20.0]), dtype=np.float32)
    )
    step_count: int = 0
    reset_seed: int | None = None
    actions: list[np.ndarray] = field(default_factory=list)
    closed: bool = False

    def _obs(self) -> np.ndarray | dict[str, np.ndarray]:
        frames = np.zeros((self.num_envs, *self.frame_size, 3), dtype=np.uint8)
        frames[..., 0] = min(self.step_count, 255)
        frames[..., 1] = np.arange(self.num_envs)[:, None, None]
        return {"rgb": frames} if self.obs_as_dict else frames

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, Any]:
        self.reset_seed, self.step_count = seed, 0
        return self._obs(), {}

    def step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, Any]:
        assert actions.shape == (self.num_envs, 2)
        self.actions.append(actions.copy())
        self.step_count += 1
        step = self.step_count
        failure: list[str | None] = [None] * self.num_envs
        terminated = np.zeros(self.num_envs, dtype=bool)
        for env, (at, reason) in self.failures.items():
            if step == at or (self.refail and step > at):
                failure[env], terminated[env] = reason, True
        truncated = np.array([self.truncate_at.get(i) == step for i in range(self.num_envs)])
        maneuver = np.full(self.num_envs, "avoidance" if step >= self.avoidance_from else "lane_stable")
        ego = {"x": np.full(self.num_envs, float(step)), "y": np.arange(self.num_envs, dtype=float)}
        info = {"failure": failure, "maneuver": maneuver, "ego": ego}
        return self._obs(), np.zeros(self.num_envs), terminated, truncated, info

    def close(self) -> None:
        self.closed = True


class MeanColourFeaturizer(Featurizer):
    """Text-aligned stand-in: a (2, 2) grid of each quadrant's mean colour (D = 3); counts its calls."""

    method = "fake"
    text_aligned = True

    def __init__(self) -> None:
        self.batch_sizes: list[int] = []

    def __call__(self, frames: torch.Tensor | np.ndarray) -> torch.Tensor:
        frames = as_frames(frames).float() / 255.0
        self.batch_sizes.append(len(frames))
        b, h, w, c = frames.shape
        return frames.view(b, 2, h // 2, 2, w // 2, c).mean((2, 4))

    def to_config(self) -> dict[str, Any]:
        return {"kind": "fake"}


class ProbePolicy(nn.Module):
    """Curvature = mean of the grid / 10, speed = 10: a policy whose output we can predict exactly."""

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        curvature = grid.float().mean((1, 2, 3)) / 10
        return torch.stack([curvature, torch.full_like(curvature, 10.0)], dim=1)


@pytest.fixture
def fakes() -> SimpleNamespace:
    """The stand-in classes (test modules cannot import conftest under --import-mode=importlib)."""
    return SimpleNamespace(
        ScriptedEnv=ScriptedEnv, MeanColourFeaturizer=MeanColourFeaturizer, ProbePolicy=ProbePolicy
    )


@pytest.fixture
def make_env() -> Any:
    created: list[ScriptedEnv] = []

    def factory(**kwargs: Any) -> Any:
        def build(
            scenario: Any, num_envs: int, horizon_s: float, control_hz: float, frame_size: Any
        ) -> ScriptedEnv:
            env = ScriptedEnv(num_envs, **kwargs)
            created.append(env)
            return env

        build.created = created  # type: ignore[attr-defined]
        return build

    return factory
