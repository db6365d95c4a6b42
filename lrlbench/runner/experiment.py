"""An experiment: the protocol every job of it shares, and the (method × order × seed) grid.

The protocol (suite, SAC settings, method options, steps, evaluation) is hashed; a database
experiment of the same name must have the same hash, so `resume` cannot silently mix settings.
The grid is not part of the hash: adding a method or a seed to an experiment adds jobs to it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lrlbench.db import JobSpec
from lrlbench.envs import FlatEnv, Suite, SuiteError
from lrlbench.methods import registry
from lrlbench.runner.engine import Schedule
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method
from lrlbench.sac.precision import resolve_precision

PRESETS_FILE = "presets.toml"
PROTOCOL_KEYS = ("steps_per_task", "eval_every", "n_eval_episodes", "checkpoint_every",
                 "lease_seconds", "n_final_episodes")


class ExperimentError(ValueError):
    """A bad grid or protocol value; the message names it and what is valid."""


@dataclass(frozen=True)
class Protocol:
    """Everything that decides a job's numbers, apart from its method, order and seed."""

    suite: Suite
    sac: SACConfig
    method_options: dict[str, dict[str, Any]]
    steps_per_task: int
    eval_every: int
    n_eval_episodes: int
    checkpoint_every: int
    lease_seconds: float = 120.0
    n_final_episodes: int | None = None
    """Episodes of the initial and end-of-task evaluations; None: n_eval_episodes. Stored
    only when set, so protocols made before it existed keep their hash."""

    def to_dict(self) -> dict[str, Any]:
        """The stored form. `steps_per_task` is stored in the "sac" section, where experiments
        made before it moved to the protocol keep it, so their hashes (and so their default
        names) are unchanged and `resume` accepts them."""
        return {
            "suite": {"name": self.suite.name, "sha256": suite_hash(self.suite),
                      "path": self.suite.path},
            "sac": {**self.sac.to_dict(), "steps_per_task": self.steps_per_task},
            "method_options": self.method_options,
            "eval_every": self.eval_every,
            "n_eval_episodes": self.n_eval_episodes,
            "checkpoint_every": self.checkpoint_every,
        } | ({} if self.n_final_episodes is None else {"n_final_episodes": self.n_final_episodes})

    @classmethod
    def from_dict(cls, d: dict[str, Any], suite: Suite) -> Protocol:
        """Rebuild a stored protocol; `suite` is the suite file loaded again from its path.

        Every method option is checked again (as `run` checks them), so a stored protocol
        that this version cannot run is refused before any job starts.
        """
        sac = dict(d["sac"])
        steps = sac.pop("steps_per_task", None)
        try:
            protocol = cls(suite=suite, sac=SACConfig.from_dict(sac),
                           method_options=d["method_options"], steps_per_task=steps,
                           eval_every=d["eval_every"], n_eval_episodes=d["n_eval_episodes"],
                           checkpoint_every=d["checkpoint_every"],
                           n_final_episodes=d.get("n_final_episodes"))
        except (TypeError, ValueError) as e:
            raise ExperimentError(f"the stored protocol is invalid here: {e}") from None
        check_method_options(protocol.method_options)
        return protocol

    def config_hash(self) -> str:
        """Hash of what decides the numbers (the suite file's path and lease excluded)."""
        d = self.to_dict()
        d["suite"].pop("path")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def build_method(self, name: str) -> Method:
        return registry.get(name).build(self.method_options.get(name))

    def schedule(self) -> Schedule:
        """The engine's view: steps, evaluations and checkpoints of every task."""
        return Schedule(steps_per_task=self.steps_per_task, eval_every=self.eval_every,
                        n_eval_episodes=self.n_eval_episodes,
                        checkpoint_every=self.checkpoint_every,
                        episode_steps=self.suite.timing.episode_steps,
                        n_final_episodes=self.n_final_episodes)


@dataclass
class Grid:
    methods: list[str]
    orders: dict[str, tuple[str, ...]]
    seeds: list[int] = field(default_factory=lambda: [0])

    def jobs(self) -> list[JobSpec]:
        """Each method's jobs by its layout: a lifelong method one job per (order, seed); the
        multi-task baseline one per seed on the first order (the order of its tasks changes
        nothing but head numbering); the reference runs one per (task, seed), each task once."""
        jobs = []
        for m in self.methods:
            layout = registry.get(m).cls.layout
            if layout == "joint":
                orders = dict([next(iter(self.orders.items()))])
            elif layout == "single-task":
                tasks = dict.fromkeys(t for order in self.orders.values() for t in order)
                orders = {t: (t,) for t in tasks}
            else:
                orders = self.orders
            jobs += [JobSpec(m, oid, order, s) for oid, order in orders.items()
                     for s in self.seeds]
        return jobs


def suite_hash(suite: Suite) -> str:
    return hashlib.sha256(repr(dataclasses.replace(suite, path="")).encode()).hexdigest()


def load_presets() -> dict[str, dict[str, Any]]:
    text = (importlib.resources.files("lrlbench.tasks") / PRESETS_FILE).read_text()
    return tomllib.loads(text)


def settings_of(preset: dict[str, Any], other: dict[str, Any]) -> dict[str, Any]:
    """`preset`'s protocol (tasks, steps, evaluations) with `other`'s SAC and method tables
    over its own, key by key: `run --settings-from`, e.g. the authors' settings on the
    calibrated protocol, without spelling the other preset out as `--set` flags."""
    merged = dict(preset)
    for name, values in other.items():
        if isinstance(values, dict):
            merged[name] = {**preset.get(name, {}), **values}
    return merged


def parse_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """`--set section.key=value` items → {section: {key: value}}; values parse as TOML."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise ExperimentError(f"malformed --set {item!r}; expected section.key=value, "
                                  "e.g. sac.batch_size=128 or ewc.reg_coef=1e4")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()  # a bare word is a string
        out.setdefault(section, {})[name] = value
    return out


def resolve_methods(names: list[str]) -> list[str]:
    known = registry.available()
    if not names:
        raise ExperimentError(f"give at least one --algo; valid: all, {', '.join(known)}")
    if "all" in names:
        return list(known)
    for n in names:
        if n not in known:
            raise ExperimentError(f"unknown method {n!r}; valid: all, {', '.join(known)}")
    return list(dict.fromkeys(names))


def resolve_orders(suite: Suite, tasks: list[str], n_orders: int | None,
                   explicit: list[str] | None) -> dict[str, tuple[str, ...]]:
    """The orders to run: an explicit one, or the suite's first N restricted to `tasks`, each
    distinct order once."""
    try:
        if explicit:
            order = suite.check_order(explicit)
            digest = hashlib.sha256(",".join(order).encode()).hexdigest()[:8]
            named = {k: v for k, v in suite.orders.items() if v == order}
            return {next(iter(named)) if named else f"custom-{digest}": order}
        suite.check_order(tasks)
    except SuiteError as e:
        raise ExperimentError(str(e)) from None
    available = list(suite.orders)
    n = 1 if n_orders is None else n_orders
    if not 1 <= n <= len(available):
        raise ExperimentError(f"--orders {n} is out of range; the suite has {len(available)} "
                              f"orders ({', '.join(available)})")
    chosen = set(tasks)
    restricted = {k: tuple(t for t in suite.orders[k] if t in chosen) for k in available[:n]}
    # On a subset of the tasks two orders can coincide (any two-task subset has only two
    # orders): run each distinct order once, under the first name that gives it.
    distinct: dict[tuple[str, ...], str] = {}
    for name, order in restricted.items():
        distinct.setdefault(order, name)
    return {name: order for order, name in distinct.items()}


def check_method_options(options: dict[str, dict[str, Any]]) -> None:
    """Every method section names a registered method whose config accepts its options."""
    known = registry.available()
    for name, values in options.items():
        if name not in known:
            raise ExperimentError(f"--set names unknown section {name!r}; valid: sac, runner, "
                                  f"{', '.join(known)}")
        try:
            known[name].config(values)
        except (TypeError, ValueError) as e:
            raise ExperimentError(f"--set {name}: {e}") from None


def build_protocol(suite: Suite, preset: dict[str, Any], sets: dict[str, dict[str, Any]],
                   steps_per_task: int | None) -> Protocol:
    """Preset values, then `--set` overrides, validated into a Protocol. A preset's method
    sections (`[paper-code.gem]`) are method options like `--set gem.…`, which override them."""
    sets = {**sets}
    for name, values in preset.items():
        if isinstance(values, dict) and name != "sac":
            sets[name] = {**values, **sets.get(name, {})}
    sac_options = {**preset.get("sac", {}), **sets.pop("sac", {})}
    if "precision" in sac_options:  # `auto` is decided here, once, and stored concrete
        try:
            sac_options["precision"] = resolve_precision(sac_options["precision"],
                                                         str(sac_options.get("device", "cpu")))
        except ValueError as e:
            raise ExperimentError(f"sac.{e}") from None
    runner = {k: preset[k] for k in PROTOCOL_KEYS if k in preset} | sets.pop("runner", {})
    if steps_per_task is not None:
        runner["steps_per_task"] = steps_per_task
    unknown = [k for k in runner if k not in PROTOCOL_KEYS]
    if unknown:
        raise ExperimentError(f"unknown runner option {unknown[0]!r}; valid: "
                              f"{', '.join(PROTOCOL_KEYS)}")
    sac_fields = {f.name for f in dataclasses.fields(SACConfig)}
    for key in sac_options:
        if key not in sac_fields:
            raise ExperimentError(f"unknown SAC option {key!r}; valid: {', '.join(sac_fields)}")
    try:
        sac = SACConfig(**sac_options)
    except (TypeError, ValueError) as e:
        raise ExperimentError(str(e)) from None
    check_method_options(sets)
    optional = {"n_final_episodes"}  # None: as n_eval_episodes
    for key in ("steps_per_task", "eval_every", "n_eval_episodes", "checkpoint_every",
                *optional):
        value = runner.get(key)
        if value is None and key in optional:
            continue
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ExperimentError(f"{key} must be a positive integer, got {value!r}")
    episode = suite.timing.episode_steps
    if runner["checkpoint_every"] % episode:
        raise ExperimentError(f"checkpoint_every must be a multiple of the episode length "
                              f"({episode}) so resumes are exact; got {runner['checkpoint_every']}")
    return Protocol(suite=suite, sac=sac, method_options=sets, **runner)


PROCESS_BYTES = 600 * 2**20
"""A worker's own footprint before any replay data: Python, torch, MuJoCo, the networks
(measured ~440 MB on the paper's shapes; rounded up)."""


def job_memory_bytes(protocol: Protocol, n_tasks: int) -> int:
    """Peak resident memory of one job: the worker itself plus every task's replay buffer as
    far as it fills (`min(capacity, steps_per_task)` rows; untouched pages cost nothing)."""
    rows = min(protocol.sac.buffer_capacity, protocol.steps_per_task)
    return PROCESS_BYTES + n_tasks * rows * _replay_row_bytes()


def _replay_row_bytes() -> int:
    """One transition in `sac.replay.ReplayBuffer` (float32 obs, action, next obs, reward,
    terminated), written out here so that sizing a run does not import torch."""
    return (2 * FlatEnv.observation_dim + FlatEnv.action_dim + 2) * 4


def check_device(device: str) -> None:
    """Refuse a CUDA device (or index) this machine does not have, in one line."""
    import torch

    from lrlbench.sac.agent import resolve_device

    try:
        resolve_device(device)
    except RuntimeError:
        found = torch.cuda.device_count() if torch.cuda.is_available() else 0
        raise ExperimentError(f"sac.device = {device!r}, but this machine has {found} CUDA "
                              "device(s); use sac.device=cpu") from None


def check_resources(protocol: Protocol, n_tasks: int, workers: int) -> None:
    """Refuse, before anything is written or spawned, a device this machine does not have or
    jobs whose memory would not fit: they would only fail one by one inside the workers."""
    check_device(protocol.sac.device)
    total, available = _memory()
    buffer = protocol.sac.buffer_capacity * _replay_row_bytes()
    if buffer > total:
        raise ExperimentError(f"sac.buffer_capacity = {protocol.sac.buffer_capacity} makes one "
                              f"task's replay buffer {_gib(buffer)}, more than this machine's "
                              f"{_gib(total)} of memory")
    need = workers * job_memory_bytes(protocol, n_tasks)
    if need > available:
        raise ExperimentError(f"{workers} worker(s) would need about {_gib(need)} "
                              f"({_gib(job_memory_bytes(protocol, n_tasks))} per job of "
                              f"{n_tasks} tasks), but {_gib(available)} is available; use "
                              "fewer --workers or a smaller sac.buffer_capacity")


def _memory() -> tuple[int, int]:
    """Total and available memory of this machine, in bytes."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return total, int(line.split()[1]) * 1024
    except OSError:
        pass
    return total, total


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB"
