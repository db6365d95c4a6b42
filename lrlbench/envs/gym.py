"""Gymnasium adapter, so SB3 or any Gymnasium agent can train on one task.

Importing this module registers ``lrlbench/DClawTurn-T0-v0`` … ``-T9-v0``; without an import,
``gymnasium.make("lrlbench.envs.gym:lrlbench/DClawTurn-T3-v0")`` does it. Episodes end by
truncation after the suite's `episode_steps` (40 in the shipped suite).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np

from lrlbench.envs import load_flat, load_suite
from lrlbench.envs.suite import Suite
from lrlbench.envs.task import ACT_DIM, OBS_DIM


class DClawTurnEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task_id: str = "T0", suite: Suite | str | Path | None = None,
                 render_mode: str | None = None) -> None:
        self.flat = load_flat(task_id, seed=0, suite=suite)
        self.render_mode = render_mode
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.flat.seed(seed)
        return self.flat.reset(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, truncated, _ = self.flat.step(np.asarray(action))
        info: dict[str, Any] = {"success": self.flat.success(), **self.flat.reward_terms()}
        return obs, float(reward), False, truncated, info

    def render(self) -> np.ndarray:
        physics = self.flat.env.physics
        physics.forward()
        return physics.render(height=240, width=320, camera_id="oblique")


def register_envs() -> None:
    """Register one Gymnasium id per task of the shipped suite."""
    for task_id in load_suite().tasks:
        env_id = f"lrlbench/DClawTurn-{task_id}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point="lrlbench.envs.gym:DClawTurnEnv",
                               kwargs={"task_id": task_id}, max_episode_steps=None)


register_envs()
