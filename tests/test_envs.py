"""The ten tasks: specs, episode length, determinism, reward formula, geometry, adapters."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import SUITE, TASK_IDS

from lrlbench.envs import ACT_DIM, OBS_DIM, load, load_flat

RESET = np.array(SUITE.claw.reset_pose * 3)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_specs_and_constant_40_step_episodes(task_id):
    env = load(task_id, seed=1, suite=SUITE)
    spec = env.action_spec()
    assert spec.shape == (ACT_DIM,) and np.all(spec.minimum == -1) and np.all(spec.maximum == 1)
    obs_spec = env.observation_spec()
    assert sum(int(np.prod(s.shape)) for s in obs_spec.values()) == OBS_DIM  # what FlatEnv sees
    for _ in range(2):  # also after an automatic reset
        ts, n = env.reset(), 0
        while not ts.last():
            ts = env.step(np.zeros(ACT_DIM))
            n += 1
        assert n == SUITE.timing.episode_steps


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_flat_env_matches_composer_env_and_is_deterministic(task_id, flat_envs):
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, (40, ACT_DIM))
    env = load(task_id, seed=7, suite=SUITE)
    ts = env.reset()
    composer_obs, composer_rewards = [], []
    for a in actions:
        ts = env.step(a)
        # The observation a dm_control user flattens, in its own order, is the engine's.
        composer_obs.append(np.concatenate([np.ravel(v) for v in ts.observation.values()]))
        composer_rewards.append(ts.reward)
    assert ts.last()
    runs = []
    for _ in range(2):
        flat = load_flat(task_id, seed=7, suite=SUITE)
        flat.reset()
        steps = [flat.step(a) for a in actions]
        runs.append((np.array([s[0] for s in steps]), np.array([s[1] for s in steps])))
        assert [s[2] for s in steps] == [False] * 39 + [True]
    np.testing.assert_array_equal(runs[0][0], runs[1][0])  # same seed, identical trajectory
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    np.testing.assert_allclose(runs[0][0], np.array(composer_obs, np.float32), atol=1e-5)
    np.testing.assert_allclose(runs[0][1], composer_rewards, atol=1e-6)
    # A different seed gives a different start (reset noise on the claw's joints).
    other = load_flat(task_id, seed=8, suite=SUITE)
    assert not np.array_equal(other.reset(), load_flat(task_id, seed=7, suite=SUITE).reset())


def _set_state(env, angle: float, qpos: np.ndarray, qvel: np.ndarray) -> None:
    physics, task = env.physics, env.task
    joints = physics.bind(task.claw.joints)
    joints.qpos, joints.qvel = qpos, qvel
    hinge = physics.bind(task.valve.hinge)
    hinge.qpos, hinge.qvel = angle, 0.0


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_reward_equals_formula_on_crafted_states(task_id):
    env = load(task_id, seed=0, suite=SUITE)
    env.reset()
    task = env.task
    # Valve at the target, claw at rest in its reset pose: both bonuses, no cost.
    _set_state(env, math.pi, RESET, np.zeros(9))
    assert task.get_reward(env.physics) == pytest.approx(60.0)
    assert task.success(env.physics)
    # Valve at the start: -5*pi, plus nothing else.
    _set_state(env, 0.0, RESET, np.zeros(9))
    assert task.get_reward(env.physics) == pytest.approx(-5 * math.pi)
    assert not task.success(env.physics)
    # Off-pose and moving, valve 0.2 rad short of the target: every term by hand.
    qpos = RESET + np.linspace(-0.1, 0.1, 9)
    qvel = np.array([0.2, 0.6, -1.0, 0.0, 0.49, -0.5, 2.0, 0.0, 0.1])
    _set_state(env, math.pi - 0.2, qpos, qvel)
    fast = np.array([0.6, -1.0, -0.5, 2.0])
    expected = (-5 * 0.2 - np.linalg.norm(qpos - RESET) - np.linalg.norm(fast) + 10)
    terms = task.reward_terms(env.physics)
    assert terms["bonus_small"] == 10 and terms["bonus_big"] == 0
    assert task.get_reward(env.physics) == pytest.approx(expected)
    # The wrap-around: an angle of 3*pi is at the target too.
    _set_state(env, 3 * math.pi, RESET, np.zeros(9))
    assert task.get_reward(env.physics) == pytest.approx(60.0)


def test_tasks_differ_in_geometry(flat_envs):
    signatures = set()
    for env in flat_envs.values():
        model = env.env.physics.model
        valve_body = model.body(f"valve_{env.task.spec.id}/valve").id
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == valve_body]
        signature = tuple(sorted(
            (int(model.geom_type[g]), *np.round(model.geom_size[g], 4),
             *np.round(model.geom_rbound[g:g + 1], 4), *np.round(model.geom_pos[g], 4))
            for g in geoms))
        signatures.add(signature)
    assert len(signatures) == len(TASK_IDS)


@pytest.mark.parametrize("task_id", ["T0", "T3", "T9"])
def test_holding_the_reset_pose_action_keeps_the_claw_still(task_id):
    quiet = dataclasses.replace(SUITE, claw=dataclasses.replace(SUITE.claw, reset_noise=0.0))
    env = load_flat(task_id, seed=0, suite=quiet)
    env.reset()
    hold = env.task.action_map.to_action(RESET)
    for _ in range(40):
        obs, _, _, _ = env.step(hold)
    np.testing.assert_allclose(obs[:9], RESET, atol=0.01)  # gravity sag only
    assert np.abs(obs[9:18]).max() < 0.01
    assert env.valve_angle == pytest.approx(0.0, abs=1e-6)


def test_targets_respect_the_speed_limit(flat_envs):
    """A full action in either direction commands the joint range's end, clipped to one control
    step's travel at the servo's speed from the current angle (ROBEL's rule), both ways."""
    env = flat_envs["T3"]
    max_step = SUITE.claw.max_joint_speed * SUITE.timing.control_timestep
    low, high = env.task.action_map.low, env.task.action_map.high  # the claw's joint ranges
    for sign in (1.0, -1.0):
        start = env.reset()[:9]  # the observation's joint angles
        env.step(np.full(ACT_DIM, sign, np.float32))
        ctrl = env._data.ctrl[env._ctrl_idx]
        wanted = np.clip(np.clip(high if sign > 0 else low, start - max_step, start + max_step),
                         low, high)
        np.testing.assert_allclose(ctrl, wanted, rtol=0, atol=1e-6)
        assert np.isclose(np.abs(ctrl - start), max_step, rtol=0, atol=1e-6).any()  # it binds


def test_scripted_gait_turns_the_valve(flat_envs):
    from lrlbench.envs.scripted import ScriptedGait

    env = flat_envs["T2"]
    ret, success = env.rollout(ScriptedGait(env))
    assert success and ret > 300


def test_gymnasium_adapter_passes_check_env():
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("lrlbench.envs.gym:lrlbench/DClawTurn-T3-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=5)
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
    _, _, terminated, truncated, info = env.step(env.action_space.sample())
    assert not terminated and not truncated and "success" in info


def test_render_writes_a_non_blank_montage(tmp_path, suite):
    from PIL import Image

    from lrlbench.envs.render import montage, render_task

    image = render_task(suite, "T3", height=60, width=80)
    assert image.shape == (60, 80, 3) and image.std() > 10
    out = montage(dataclasses.replace(suite, tasks={k: suite.tasks[k] for k in ("T0", "T9")}),
                  tmp_path / "fig1.png")
    pixels = np.asarray(Image.open(out).convert("L"), dtype=float)
    assert pixels.std() > 10
