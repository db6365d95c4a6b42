"""The multi-head SAC engine: one shared actor, per-task critics and buffers, method hooks."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import random
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method, TaskContext, overridden_hooks
from lrlbench.sac.networks import (
    Actor,
    ActorSpec,
    StackedTwinQ,
    TwinQ,
    squashed_gaussian,
    xavier_init,
)
from lrlbench.sac.replay import Batch, ReplayBuffer

CHECKPOINT_FORMAT = 1


class SACAgent:
    """Soft Actor-Critic over a sequence of tasks, after Yang et al.

    The actor (shared trunk + one head per task) is the only part a lifelong ``method`` acts
    on; each task has its own twin critic, target critic, optimiser, temperature and replay
    buffer. All randomness comes from ``generator`` (torch) and ``np_rng`` (numpy), both
    seeded from ``seed`` and saved in checkpoints, so runs and resumed runs are bit-identical.
    Methods use its public members only (see ``lrlbench.sac.hooks.TaskContext``).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        num_tasks: int,
        config: SACConfig,
        seed: int,
        method: Method | None = None,
    ) -> None:
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.num_tasks = num_tasks
        self.config = config
        self.method = Method() if method is None else method
        self.device = resolve_device(config.device)
        # Separate streams for initialisation, torch sampling and numpy sampling.
        seeds = np.random.SeedSequence(seed)
        init_seed, torch_seed = (int(s) for s in seeds.generate_state(2, dtype=np.uint64))
        self.generator = torch.Generator(device=self.device).manual_seed(torch_seed)
        self.np_rng = np.random.default_rng(seeds.spawn(1)[0])

        self.spec = ActorSpec.from_config(obs_dim, act_dim, num_tasks, config)
        with torch.random.fork_rng(devices=[]):  # init from our seed, global RNG untouched
            torch.manual_seed(init_seed)
            actor = self.method.build_actor(self.spec)
            self.actor: Actor = (Actor(self.spec) if actor is None else actor).to(self.device)
            self.critics = [
                TwinQ(obs_dim, act_dim, config.critic_hidden).to(self.device)
                for _ in range(num_tasks)
            ]
            if config.init == "xavier":
                xavier_init(self.actor if actor is None else None, self.critics)
        self.critic_targets = [copy.deepcopy(c).requires_grad_(False) for c in self.critics]
        self.actor_optimizer = _adam(self.actor.parameters(), config.actor_lr)
        self.critic_optimizers = [_adam(c.parameters(), config.critic_lr) for c in self.critics]
        self._actor_params = list(self.actor.parameters())
        self._polyak_pairs = [
            (list(t.parameters()), list(c.parameters()))
            for t, c in zip(self.critic_targets, self.critics, strict=True)
        ]

        self.auto_alpha = config.alpha_mode == "auto"
        self.target_entropy = -float(act_dim)
        self.log_alpha = [
            torch.tensor(math.log(config.alpha), device=self.device, requires_grad=self.auto_alpha)
            for _ in range(num_tasks)
        ]
        self.alpha_optimizers = (
            [_adam([a], config.alpha_lr) for a in self.log_alpha] if self.auto_alpha else []
        )

        self.buffers = [
            ReplayBuffer(obs_dim, act_dim, config.buffer_capacity, self.device)
            for _ in range(num_tasks)
        ]
        self.env_steps = 0
        self.num_updates = 0
        self.context = TaskContext(task=0, agent=self)
        self._hooks = overridden_hooks(self.method)
        # past_actor_loss's frozen snapshot of some tasks' critics and temperatures, dropped
        # when one of those tasks trains or a checkpoint is loaded.
        self._past: tuple[tuple[int, ...], StackedTwinQ, Tensor | float] | None = None
        # act() writes observations into this preallocated row through a numpy view (cheaper
        # than torch.from_numpy, and read-only env arrays trigger no warning), then moves it
        # to the device only if that is not the CPU.
        self._act_cpu = torch.empty(1, obs_dim, pin_memory=self.device.type == "cuda")
        self._act_np = self._act_cpu.numpy()
        self._act_obs = self._act_cpu.to(self.device)

    # ----------------------------------------------------------------- acting and data
    def act(self, obs: np.ndarray, task: int, deterministic: bool) -> np.ndarray:
        """Action in [-1, 1] (float32) for one observation, without building autograd state.

        Always computed in fp32 (bf16 only pays off for batched updates).
        """
        self._act_np[0] = obs
        with torch.inference_mode():
            if self._act_obs is not self._act_cpu:
                # Pinned, so no stream sync; the row is free again once the action is read.
                self._act_obs.copy_(self._act_cpu, non_blocking=True)
            if deterministic:
                action = self.actor.deterministic(self._act_obs, task)
            else:
                action, _ = self.actor.sample(self._act_obs, task, self.generator)
            return action[0].cpu().numpy()

    def random_action(self) -> np.ndarray:
        """Uniform action in [-1, 1]^act_dim from the agent's numpy generator."""
        return self.np_rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)

    def explore(self, obs: np.ndarray, task: int) -> np.ndarray:
        """Training-time action: uniform for the task's first ``random_steps`` (or the policy
        of the head the method's ``exploration_task`` names), then sampled."""
        if self.buffers[task].num_added < self.config.random_steps:
            if "exploration_task" in self._hooks:
                head = self.method.exploration_task(self._ctx(task))
                if head is not None:
                    return self.act(obs, head, deterministic=False)
            return self.random_action()
        return self.act(obs, task, deterministic=False)

    def observe(
        self,
        task: int,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        """Store a transition in ``task``'s buffer.

        ``terminated`` marks a true end (no bootstrap from ``next_obs``), never a time limit.
        """
        self.buffers[task].add(obs, action, reward, next_obs, terminated)
        self.env_steps += 1

    def can_update(self, task: int) -> bool:
        """Whether ``task``'s buffer holds ``learning_starts`` (and at least one) transitions."""
        return len(self.buffers[task]) >= max(self.config.learning_starts, 1)

    # ----------------------------------------------------------------- task boundaries
    def begin_task(self, task: int) -> None:
        """Mark ``task`` as current and run the method's ``before_task`` hook; with
        ``reset_optimizer``, a new task after the first gets a fresh actor Adam."""
        if task not in self.context.seen_tasks:
            if self.config.reset_optimizer and self.context.seen_tasks:
                self.actor_optimizer = _adam(self.actor.parameters(), self.config.actor_lr)
            self.context.seen_tasks.append(task)
        self.method.before_task(self._ctx(task))

    def end_task(self, task: int) -> None:
        """Run the method's ``after_task`` hook at the task's last step."""
        self.method.after_task(self._ctx(task))

    def _ctx(self, task: int) -> TaskContext:
        self.context.task = task
        self.context.global_step = self.env_steps
        return self.context

    # ----------------------------------------------------------------- losses
    def alpha(self, task: int) -> float:
        """Current entropy temperature of ``task``."""
        return math.exp(self.log_alpha[task].item()) if self.auto_alpha else self.config.alpha

    def _alpha_value(self, task: int) -> Tensor | float:
        # A Python float in fixed mode keeps the hot path free of an extra tensor op.
        return self.log_alpha[task].detach().exp() if self.auto_alpha else self.config.alpha

    def autocast(self) -> contextlib.AbstractContextManager[Any]:
        """The precision context of every network forward pass (bf16 autocast or none)."""
        if self.config.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def td_target(self, task: int, batch: Batch, alpha: Tensor | float | None = None) -> Tensor:
        """Soft Bellman target r + γ(1 − terminated)(min Q_targ(s', a') − α log π(a'|s'))."""
        if alpha is None:
            alpha = self._alpha_value(task)
        with torch.no_grad():
            with self.autocast():
                next_action, next_log_prob = self.actor.sample(batch.next_obs, task, self.generator)
                next_q = self.critic_targets[task](batch.next_obs, next_action)
            soft_value = torch.minimum(next_q[0], next_q[1]) - alpha * next_log_prob
            return batch.reward + self.config.gamma * (1.0 - batch.terminated) * soft_value

    def critic_loss(self, task: int, batch: Batch, target: Tensor) -> tuple[Tensor, Tensor]:
        """MSE(Q1, target) + MSE(Q2, target) of ``task``'s critic, and the (2, batch) Q values."""
        with self.autocast():
            q = self.critics[task](batch.obs, batch.action)
        return (q - target).square().mean(dim=1).sum(), q

    def _actor_loss(self, task: int, obs: Tensor, alpha: Tensor | float) -> tuple[Tensor, Tensor]:
        """SAC actor loss and log pi; the critic is evaluated with detached weights."""
        with self.autocast():
            action, log_prob = self.actor.sample(obs, task, self.generator)
            q = self.critics[task](obs, action, detach_params=True)
        return (alpha * log_prob - torch.minimum(q[0], q[1])).mean(), log_prob

    def actor_loss(self, task: int, batch: Batch, entropy: bool = True) -> Tensor:
        """alpha log pi - min Q on ``batch`` with ``task``'s head and (frozen) critic; without
        ``entropy``, - min Q alone (the paper authors' reference loss of GEM and A-GEM).

        For methods that need one task's loss (GEM, A-GEM); gradients reach the actor only.
        """
        return self._actor_loss(task, batch.obs, self._alpha_value(task) if entropy else 0.0)[0]

    def past_actor_loss(self, tasks: Sequence[int], obs: Tensor, noise: Tensor | None = None,
                        entropy: bool = True) -> Tensor:
        """Mean over all rows of ``alpha_k log pi_k - min Q^k``, row block k of ``obs``
        (K, m, obs) through task ``tasks[k]``'s head, frozen critic and temperature; without
        ``entropy``, of ``- min Q^k`` alone (as ``actor_loss``).

        One batched pass for all K tasks (one trunk pass, one matmul per head and critic
        layer); for methods that replay past tasks (ER, CLOS) or take their gradient (A-GEM,
        GEM). With equal blocks the mean over all rows is the mean of the K tasks' losses.
        ``noise`` (K, m, act) is drawn from ``generator`` unless given. Gradients reach the
        actor only.
        """
        critics, alpha = self._past_critics(tuple(tasks))
        with self.autocast():
            features = self.actor.stacked_features(obs, tasks)
            mean, log_std = self.actor.stacked_head(features, tasks)
        if noise is None:
            noise = torch.randn(mean.shape, generator=self.generator, device=mean.device)
        action, log_prob = squashed_gaussian(mean, log_std, noise)
        with self.autocast():
            min_q = critics.min_q(obs, action)
        return ((alpha * log_prob - min_q) if entropy else -min_q).mean()

    def _past_critics(self, tasks: tuple[int, ...]) -> tuple[StackedTwinQ, Tensor | float]:
        if self._past is None or self._past[0] != tasks:
            alpha = (torch.stack([self.log_alpha[k].detach().exp() for k in tasks]).unsqueeze(1)
                     if self.auto_alpha else self.config.alpha)
            self._past = (tasks, StackedTwinQ([self.critics[k] for k in tasks]), alpha)
        return self._past[1], self._past[2]

    # ----------------------------------------------------------------- update
    def update(self, task: int, metrics: bool = True) -> dict[str, float] | None:
        """One gradient step on ``task``: critic, actor (through the method's hooks), α, targets.

        With ``metrics``, they are stacked and converted once: one device-to-host sync on a
        GPU; without, None and no sync (the training loop asks only at episode ends).
        """
        cfg = self.config
        hooks = self._hooks
        batch = self.buffers[task].sample(cfg.batch_size, self.generator)
        alpha = self._alpha_value(task)

        # Critic.
        critic_loss, q = self.critic_loss(task, batch, self.td_target(task, batch, alpha))
        critic_optimizer = self.critic_optimizers[task]
        critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_optimizer.step()
        if self._past is not None and task in self._past[0]:
            self._past = None

        # Actor.
        ctx = self._ctx(task) if hooks else self.context
        if "actor_batch" in hooks:
            batch = self.method.actor_batch(batch, ctx)
        actor_loss, log_prob = self._actor_loss(task, batch.obs, alpha)
        terms = self.method.loss_terms(self.actor, batch, ctx) if "loss_terms" in hooks else {}
        total = actor_loss
        for term in terms.values():
            total = total + term
        self.actor_optimizer.zero_grad(set_to_none=True)
        total.backward()
        if "transform_grads" in hooks:
            self.method.transform_grads(self._actor_params, ctx)
        self.actor_optimizer.step()
        if "after_update" in hooks:
            self.method.after_update(ctx)

        names = ["critic_loss", "actor_loss", "q", "entropy", *terms]
        values = [
            critic_loss.detach(),
            actor_loss.detach(),
            q.detach().mean(),
            -log_prob.detach().mean(),
            *(t.detach() for t in terms.values()),
        ]
        # Temperature, from the log pi of the actor step (pre-step policy, as in SB3).
        if self.auto_alpha:
            log_alpha = self.log_alpha[task]
            alpha_loss = -(log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            alpha_optimizer = self.alpha_optimizers[task]
            alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            alpha_optimizer.step()
            names += ["alpha_loss", "alpha"]
            values += [alpha_loss.detach(), log_alpha.detach().exp()]

        target_params, online_params = self._polyak_pairs[task]
        torch._foreach_lerp_(target_params, online_params, cfg.tau)
        self.num_updates += 1
        if not metrics:
            return None
        out = dict(zip(names, torch.stack(values).tolist(), strict=True))
        if not self.auto_alpha:
            out["alpha"] = cfg.alpha
        return out

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically; loadable with ``weights_only=True``.

        Like ``nn.Module.state_dict`` it holds references to live tensors: save it (or copy it)
        before training on.
        """
        version, internal, gauss_next = random.getstate()
        return {
            "format": CHECKPOINT_FORMAT,
            "shape": [self.obs_dim, self.act_dim, self.num_tasks],
            "config": self.config.to_dict(),
            "actor": self.actor.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critics": [c.state_dict() for c in self.critics],
            "critic_targets": [c.state_dict() for c in self.critic_targets],
            "critic_optimizers": [o.state_dict() for o in self.critic_optimizers],
            "log_alpha": [a.detach().clone() for a in self.log_alpha],
            "alpha_optimizers": [o.state_dict() for o in self.alpha_optimizers],
            "buffers": [b.state_dict() for b in self.buffers],
            "env_steps": self.env_steps,
            "num_updates": self.num_updates,
            "seen_tasks": list(self.context.seen_tasks),
            "torch_rng": self.generator.get_state(),
            "numpy_rng": self.np_rng.bit_generator.state,
            "python_rng": {"version": version, "internal": list(internal), "gauss": gauss_next},
            "method": self.method.state_dict(),
            "method_config": method_settings(self.method),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a ``state_dict`` into an agent built with the same shapes and config."""
        if state["format"] != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {state['format']} is not {CHECKPOINT_FORMAT}")
        shape = [self.obs_dim, self.act_dim, self.num_tasks]
        if list(state["shape"]) != shape:
            raise ValueError(
                f"checkpoint (obs_dim, act_dim, num_tasks) = {state['shape']}, agent has {shape}"
            )
        ours, theirs = self.config.to_dict(), state["config"]
        if ours != theirs:
            diff = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
            raise ValueError(f"checkpoint config differs from the agent's in {diff}")
        check_method_settings(self.method, state)

        self.actor.load_state_dict(state["actor"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        for items, key in (
            (self.critics, "critics"),
            (self.critic_targets, "critic_targets"),
            (self.critic_optimizers, "critic_optimizers"),
            (self.alpha_optimizers, "alpha_optimizers"),
            (self.buffers, "buffers"),
        ):
            for item, item_state in zip(items, state[key], strict=True):
                item.load_state_dict(item_state)
        with torch.no_grad():
            for log_alpha, saved in zip(self.log_alpha, state["log_alpha"], strict=True):
                log_alpha.copy_(saved)
        self.env_steps = state["env_steps"]
        self.num_updates = state["num_updates"]
        self.context.seen_tasks[:] = state["seen_tasks"]
        self.generator.set_state(state["torch_rng"])
        self.np_rng.bit_generator.state = state["numpy_rng"]
        py = state["python_rng"]
        random.setstate((py["version"], tuple(py["internal"]), py["gauss"]))
        # A worker loads checkpoints onto the CPU (runner.checkpoint.load): the method's
        # tensors (anchors, Fishers, importances, cloned rows) go back to the agent's device.
        self.method.load_state_dict(to_device(state["method"], self.device))
        self._past = None


def method_settings(method: Method) -> dict[str, Any]:
    """A method's settings as JSON values: its defaults are not in the protocol's hash (only
    the options a user set are), so a checkpoint records them all."""
    config = getattr(method, "config", None)  # a Method subclass may keep none
    return (json.loads(json.dumps(dataclasses.asdict(config)))
            if dataclasses.is_dataclass(config) else {})


def check_method_settings(method: Method, agent_state: dict[str, Any]) -> None:
    """Refuse (ValueError) a checkpoint's agent state whose method settings differ from
    ``method``'s; checkpoints of lrlbench before they were recorded carry none and pass."""
    ours = method_settings(method)
    theirs = agent_state.get("method_config", ours)
    if theirs != ours:
        theirs = theirs if isinstance(theirs, dict) else {}
        diff = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
        raise ValueError(f"checkpoint's {method.name} settings differ from this lrlbench's in "
                         f"{diff} (changed defaults?); resume with the lrlbench that started "
                         f"the job, or delete the checkpoint to restart it")


def to_device(state: Any, device: torch.device) -> Any:
    """``state`` (nested dicts, lists and tuples) with every tensor moved to ``device``."""
    if isinstance(state, Tensor):
        return state.to(device)
    if isinstance(state, dict):
        return {k: to_device(v, device) for k, v in state.items()}
    if isinstance(state, list):
        return [to_device(v, device) for v in state]
    if isinstance(state, tuple):
        return tuple(to_device(v, device) for v in state)
    return state


def _adam(params: Any, lr: float) -> torch.optim.Adam:
    # fused: one vectorised pass per tensor; measured ~1 ms/update faster than foreach on CPU.
    return torch.optim.Adam(params, lr=lr, fused=True)


def resolve_device(name: str) -> torch.device:
    """The torch device `name` names; a RuntimeError if it is a CUDA device this machine lacks
    (the one check: `runner.experiment.check_device` turns it into a user's one-line error)."""
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            f"SACConfig.device = {name!r} was asked for, but CUDA is not available here; "
            "use device='cpu'"
        )
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise RuntimeError(f"SACConfig.device = {name!r} was asked for, but this machine has "
                           f"{torch.cuda.device_count()} CUDA device(s)")
    if device.type == "cuda":  # cuBLAS reproduces its sums only with a fixed workspace; read
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # at its first use
    return device
