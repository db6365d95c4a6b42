"""`ValveTurn`: turn the valve from its start angle to the target with the claw.

The action-to-target mapping and the reward are pure numpy functions of the physics state so the
composer task and the engine's fast adapter (`FlatEnv`) share one definition.
"""

from __future__ import annotations

import math

import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_env import specs

from lrlbench.envs.claw import Claw
from lrlbench.envs.suite import RewardSpec, Suite, TaskSpec
from lrlbench.envs.valve import Valve

OBS_DIM = 21
ACT_DIM = 9
REWARD_TERMS = ("target_dist_cost", "pose_diff_cost", "joint_vel_cost", "bonus_small",
                "bonus_big")


def wrap_angle(x: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (x + math.pi) % (2 * math.pi) - math.pi


class ActionMap:
    """Actions in [-1, 1]^9 → joint position targets, clipped to the servo's speed limit.

    As in ROBEL, a target may lie at most `max_joint_speed * control_timestep` from the current
    joint angle, so a policy cannot command instantaneous jumps.
    """

    def __init__(self, low: np.ndarray, high: np.ndarray, max_step: float) -> None:
        self.low, self.high = low, high
        self.mid, self.half = (high + low) / 2, (high - low) / 2
        self.max_step = max_step
        self._buf = np.empty_like(low)
        self._bound = np.empty_like(low)

    def __call__(self, action: np.ndarray, qpos: np.ndarray, out: np.ndarray) -> np.ndarray:
        # ufuncs with `out=` rather than np.clip: this runs every control step.
        buf, bound = self._buf, self._bound
        np.minimum(np.maximum(action, -1.0, out=buf), 1.0, out=buf)
        np.multiply(buf, self.half, out=out)
        out += self.mid
        np.minimum(out, np.add(qpos, self.max_step, out=bound), out=out)
        np.maximum(out, np.subtract(qpos, self.max_step, out=bound), out=out)
        np.minimum(out, self.high, out=out)
        return np.maximum(out, self.low, out=out)

    def to_action(self, target: np.ndarray) -> np.ndarray:
        """The action whose target is `target` (inverse of the linear map)."""
        return ((np.asarray(target) - self.mid) / self.half).astype(np.float32)


class Reward:
    """ROBEL's DClawTurn reward, term by term."""

    def __init__(self, spec: RewardSpec, reset_pose: np.ndarray, target: float) -> None:
        self.spec, self.reset_pose, self.target = spec, reset_pose, target

    def error(self, angle: float) -> float:
        """Signed target error wrapped to [-pi, pi)."""
        return wrap_angle(self.target - angle)

    def _values(self, qpos: np.ndarray, qvel: np.ndarray, angle: float) -> tuple[float, ...]:
        s = self.spec
        dist = abs(self.error(angle))
        diff = qpos - self.reset_pose
        fast = qvel[np.abs(qvel) >= s.joint_vel_threshold]
        return (
            s.target_dist * dist,
            s.pose_diff * math.sqrt(float(diff @ diff)),
            s.joint_vel * math.sqrt(float(fast @ fast)),
            s.bonus_small * (dist < s.bonus_small_threshold),
            s.bonus_big * (dist < s.bonus_big_threshold),
        )

    def terms(self, qpos: np.ndarray, qvel: np.ndarray, angle: float) -> dict[str, float]:
        """The reward's terms by name (see `REWARD_TERMS`)."""
        return dict(zip(REWARD_TERMS, self._values(qpos, qvel, angle), strict=True))

    def __call__(self, qpos: np.ndarray, qvel: np.ndarray, angle: float) -> float:
        return sum(self._values(qpos, qvel, angle))

    def success(self, angle: float) -> bool:
        return abs(self.error(angle)) < self.spec.success_threshold


_CAMERA_POS = (0.2, -0.2, 0.27)


def _look_at(pos: tuple[float, ...], target: tuple[float, ...]) -> list[float]:
    """MuJoCo `xyaxes` of a camera at `pos` looking at `target` with z up."""
    forward = np.subtract(target, pos) / np.linalg.norm(np.subtract(target, pos))
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return [*right, *np.cross(right, forward)]


class ValveArena(composer.Arena):
    """An empty world with lights and the cameras used for rendering."""

    def _build(self, name: str = "arena") -> None:
        super()._build(name=name)
        self.mjcf_model.visual.headlight.set_attributes(ambient=[0.4, 0.4, 0.4],
                                                        diffuse=[0.6, 0.6, 0.6])
        self.mjcf_model.worldbody.add("light", pos=[0.3, -0.3, 0.6], dir=[-0.5, 0.5, -1])
        self.mjcf_model.worldbody.add("geom", name="ground", type="plane", size=[0.4, 0.4, 0.01],
                                      pos=[0, 0, -0.06], rgba=[0.85, 0.85, 0.82, 1],
                                      contype=0, conaffinity=0)
        self.mjcf_model.worldbody.add("camera", name="oblique", pos=_CAMERA_POS,
                                      xyaxes=_look_at(_CAMERA_POS, (0.0, 0.0, 0.07)))


class ValveTurn(composer.Task):
    """Turn the valve of one task's shape from `start_angle` to `target_angle`."""

    def __init__(self, suite: Suite, task: TaskSpec) -> None:
        self.suite, self.spec = suite, task
        self._arena = ValveArena()
        self.claw = Claw(suite.claw)
        self.valve = Valve(task, suite.valve)
        self._arena.attach(self.claw)
        self._arena.attach(self.valve)
        timing = suite.timing
        self.set_timesteps(control_timestep=timing.control_timestep,
                           physics_timestep=timing.physics_timestep)
        self.action_map = ActionMap(self.claw.joint_low, self.claw.joint_high,
                                    suite.claw.max_joint_speed * timing.control_timestep)
        self.reward_fn = Reward(suite.reward, self.claw.reset_pose, suite.valve.target_angle)
        self._targets = np.zeros(ACT_DIM)
        self._task_observables = {
            "valve_cos_sin": observable.Generic(self._valve_cos_sin),
            "target_error": observable.Generic(
                lambda physics: np.array([self.reward_fn.error(self._angle(physics))])),
        }
        # The engine's observation, in its order: what FlatEnv computes from raw MuJoCo.
        self._enabled = (self.claw.observables.joint_positions,
                         self.claw.observables.joint_velocities,
                         *self._task_observables.values())
        for obs in self._enabled:
            obs.enabled = True

    @property
    def root_entity(self) -> ValveArena:
        return self._arena

    @property
    def task_observables(self) -> dict[str, observable.Observable]:
        return self._task_observables

    @property
    def observables(self) -> dict[str, observable.Observable]:
        """Every observable, the enabled ones first and in `FlatEnv`'s order (joint positions,
        joint velocities, valve cos/sin, target error), so that a dm_control user flattening
        the observation sees the same 21 values as the engine. The valve's raw angle stays
        available (disabled): cos/sin carry it without the wrap-around."""
        named = super().observables
        first = {id(obs) for obs in self._enabled}
        ordered = {key: obs for obs in self._enabled for key, o in named.items() if o is obs}
        return ordered | {k: o for k, o in named.items() if id(o) not in first}

    def action_spec(self, physics: object) -> specs.BoundedArray:
        return specs.BoundedArray((ACT_DIM,), np.float32, -1.0, 1.0, name="joint_targets")

    def _angle(self, physics: composer.Physics) -> float:
        return float(physics.bind(self.valve.hinge).qpos[0])

    def _valve_cos_sin(self, physics: composer.Physics) -> np.ndarray:
        angle = self._angle(physics)
        return np.array([math.cos(angle), math.sin(angle)])

    def initialize_episode(self, physics: composer.Physics,
                           random_state: np.random.RandomState) -> None:
        noise = self.suite.claw.reset_noise
        qpos = self.claw.reset_pose + random_state.uniform(-noise, noise, ACT_DIM)
        qpos = np.clip(qpos, self.claw.joint_low, self.claw.joint_high)
        joints = physics.bind(self.claw.joints)
        joints.qpos, joints.qvel = qpos, 0.0
        physics.bind(self.claw.mjcf_model.find_all("actuator")).ctrl = qpos
        hinge = physics.bind(self.valve.hinge)
        hinge.qpos, hinge.qvel = self.suite.valve.start_angle, 0.0

    def before_step(self, physics: composer.Physics, action: np.ndarray,
                    random_state: np.random.RandomState) -> None:
        joints = physics.bind(self.claw.joints)
        self.action_map(action, joints.qpos, self._targets)
        physics.bind(self.claw.mjcf_model.find_all("actuator")).ctrl = self._targets

    def reward_terms(self, physics: composer.Physics) -> dict[str, float]:
        joints = physics.bind(self.claw.joints)
        return self.reward_fn.terms(joints.qpos, joints.qvel, self._angle(physics))

    def get_reward(self, physics: composer.Physics) -> float:
        return sum(self.reward_terms(physics).values())

    def success(self, physics: composer.Physics) -> bool:
        return self.reward_fn.success(self._angle(physics))
