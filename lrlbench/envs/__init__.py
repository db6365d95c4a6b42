"""The ten D'Claw valve-turning tasks, composed with dm_control (PyMJCF + composer).

`suite` parses and validates the suite file (`tasks/dclaw10.toml`: geometry, physics, reward,
orders); `claw`, `valve` and `task` build the composer entities and the task; `flat` is the
engine's fast adapter over raw MuJoCo (`FlatEnv`: the same observation and reward as the
composer environment, without its per-step overhead); `gym` registers Gymnasium environments;
`render` and `scripted` serve `lrlbench tasks render | check`. `load` and `load_flat` are the
entry points.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen rendering; must precede dm_control

from pathlib import Path

from dm_control import composer

from lrlbench.envs.flat import FlatEnv
from lrlbench.envs.suite import Suite, SuiteError, TaskSpec, load_suite
from lrlbench.envs.task import ACT_DIM, OBS_DIM, ValveTurn

__all__ = ["ACT_DIM", "OBS_DIM", "FlatEnv", "Suite", "SuiteError", "TaskSpec", "ValveTurn",
           "load", "load_flat", "load_suite"]


def _as_suite(suite: Suite | str | Path | None) -> Suite:
    return suite if isinstance(suite, Suite) else load_suite(suite)


def load(task_id: str, seed: int | None = None,
         suite: Suite | str | Path | None = None) -> composer.Environment:
    """A composer environment for one task, compiled once (not every episode)."""
    s = _as_suite(suite)
    task = ValveTurn(s, s.task(task_id))
    # Half a control step of slack so float accumulation of physics time cannot add a step.
    time_limit = (s.timing.episode_steps - 0.5) * s.timing.control_timestep
    return composer.Environment(task, time_limit=time_limit, random_state=seed,
                                strip_singleton_obs_buffer_dim=True,
                                recompile_mjcf_every_episode=False)


def load_flat(task_id: str, seed: int | None = None,
              suite: Suite | str | Path | None = None) -> FlatEnv:
    """The engine's fast flat-observation adapter for one task."""
    return FlatEnv(load(task_id, seed=seed, suite=suite))
