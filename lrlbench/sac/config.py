"""Hyper-parameters of the SAC engine, with the defaults used by Yang et al."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

ALPHA_MODES = ("fixed", "auto")
PRECISIONS = ("fp32", "bf16")
INITS = ("default", "xavier")
OMITTED_AT_DEFAULT = frozenset({"single_head", "reset_optimizer", "critic_regularisation",
                                "init"})
"""Options that ``to_dict`` stores only when set, keeping older protocols' hashes."""


@dataclass(frozen=True)
class SACConfig:
    """Everything that decides how the SAC engine learns; frozen so a run cannot drift.

    Values are checked once in ``__post_init__`` so a bad config fails at construction,
    not thousands of steps into a run.
    """

    actor_hidden: tuple[int, ...] = (256, 256)
    """Widths of the actor trunk's hidden layers (bias-free, ReLU)."""
    trunk_out: int = 512
    """Width of the shared trunk's output features that every task head reads."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Widths of each Q network's hidden layers (ReLU, with bias)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor (trunk and heads)."""
    critic_lr: float = 3e-4
    """Adam learning rate of each task's twin critics."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log alpha when ``alpha_mode == "auto"``."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak coefficient of the target critics (fraction of the online weights taken)."""
    batch_size: int = 256
    """Transitions per gradient update."""
    alpha: float = 0.2
    """Entropy temperature; the fixed value, or the initial value in auto mode."""
    alpha_mode: str = "fixed"
    """"fixed" keeps alpha constant; "auto" learns log alpha with target entropy -|A|."""
    random_steps: int = 10_000
    """Uniform-random actions for this many steps at the start of each task."""
    learning_starts: int = 1_000
    """Updates begin once the task's buffer holds this many transitions."""
    updates_per_step: int = 1
    """Gradient updates per environment step once learning has started."""
    buffer_capacity: int = 100_000
    """Replay capacity of each task's own buffer."""
    log_std_min: float = -20.0
    """Lower clamp of the policy's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clamp of the policy's log standard deviation."""
    device: str = "cpu"
    """Torch device: "cpu", or "cuda"/"cuda:N" when asked for and available."""
    precision: str = "fp32"
    """"fp32", or "bf16" to run the network forward passes under bfloat16 autocast."""
    init: str = "default"
    """Weight initialisation of the default actor and the critics: "default" (PyTorch's,
    uniform in ±1/sqrt(fan_in)) or "xavier" (Xavier-uniform weights, gain 1, biases as PyTorch
    sets them: the paper authors' code, yangfanthu/ll_orthog model.py lines 13-15). A method's
    own actor (Oracle, CLOS, APD, PackNet) keeps its own initialisation."""
    # Continual World's ablations (Wołczyk et al. 2021, Sec. 5). Stored only when set (see
    # ``to_dict``), so protocols and checkpoints made before they existed keep their hash.
    single_head: bool = False
    """One head shared by every task (the task-agnostic setting) instead of one per task."""
    reset_optimizer: bool = False
    """Start a fresh actor Adam (no moments) when each new task begins; False keeps one
    Adam for the whole run, as before."""
    critic_regularisation: bool = False
    """Also apply the method to the critic. Every task here has its own critic, trained only
    on that task, so no critic is shared and none can be forgotten: True is refused with an
    error rather than silently doing nothing."""

    def __post_init__(self) -> None:
        # JSON round-trips tuples as lists; normalise so equality and hashing still hold.
        for name in ("actor_hidden", "critic_hidden"):
            if isinstance(getattr(self, name), list):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        checks: list[tuple[str, bool, str]] = [
            ("actor_hidden", _positive_ints(self.actor_hidden), "a tuple of positive ints"),
            ("trunk_out", _positive_int(self.trunk_out), "a positive int"),
            ("critic_hidden", _positive_ints(self.critic_hidden), "a tuple of positive ints"),
            ("actor_lr", _positive(self.actor_lr), "a finite positive number"),
            ("critic_lr", _positive(self.critic_lr), "a finite positive number"),
            ("alpha_lr", _positive(self.alpha_lr), "a finite positive number"),
            ("gamma", _number(self.gamma) and 0.0 <= self.gamma <= 1.0, "in [0, 1]"),
            ("tau", _number(self.tau) and 0.0 < self.tau <= 1.0, "in (0, 1]"),
            ("batch_size", _positive_int(self.batch_size), "a positive int"),
            ("alpha", _positive(self.alpha), "a finite positive number"),
            ("alpha_mode", self.alpha_mode in ALPHA_MODES, f"one of {ALPHA_MODES}"),
            ("random_steps", _non_negative_int(self.random_steps), "an int >= 0"),
            ("learning_starts", _non_negative_int(self.learning_starts), "an int >= 0"),
            ("updates_per_step", _positive_int(self.updates_per_step), "a positive int"),
            ("buffer_capacity", _positive_int(self.buffer_capacity), "a positive int"),
            ("log_std_min", _number(self.log_std_min), "a finite number"),
            (
                "log_std_max",
                _number(self.log_std_max)
                and _number(self.log_std_min)
                and self.log_std_max > self.log_std_min,
                "a finite number greater than log_std_min",
            ),
            ("device", _device(self.device), '"cpu", "cuda" or "cuda:N"'),
            ("precision", self.precision in PRECISIONS, f"one of {PRECISIONS}"),
            ("init", self.init in INITS, f"one of {INITS}"),
            ("single_head", isinstance(self.single_head, bool), "a bool"),
            ("reset_optimizer", isinstance(self.reset_optimizer, bool), "a bool"),
            (
                "critic_regularisation",
                self.critic_regularisation is False,
                "False: each task has its own critic, trained only on that task, so there is "
                "no shared critic to regularise (Continual World's ablation needs one)",
            ),
        ]
        for name, ok, valid in checks:
            if not ok:
                raise ValueError(
                    f"SACConfig.{name} = {getattr(self, name)!r} is invalid; it must be {valid}"
                )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (tuples become lists) for storing the config next to results.

        Fields added after the first stored protocols (``OMITTED_AT_DEFAULT``) appear only
        when they differ from their default, so a default config hashes as it always did.
        """
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in dataclasses.fields(self)
            if not (f.name in OMITTED_AT_DEFAULT and getattr(self, f.name) == f.default)
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SACConfig:
        """Inverse of ``to_dict``; unknown keys are an error so typos cannot pass silently."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"SACConfig.from_dict got unknown fields {unknown}")
        return cls(**data)


def _number(value: object) -> bool:
    """A finite int or float; a bool is not a number, and NaN or inf would only fail later."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def _positive(value: object) -> bool:
    return _number(value) and value > 0  # type: ignore[operator]


def _positive_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def _non_negative_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _positive_ints(value: object) -> bool:
    return isinstance(value, tuple) and len(value) > 0 and all(_positive_int(v) for v in value)


def _device(value: object) -> bool:
    if not isinstance(value, str):
        return False
    if value in ("cpu", "cuda"):
        return True
    prefix, _, index = value.partition(":")
    return prefix == "cuda" and index.isdigit()
