"""The benchmark as data: a TOML suite file parsed into frozen, validated dataclasses.

Every number that defines a task (claw geometry, actuators, timing, reward weights, valve shapes,
task orders) lives in the suite file, so a user can audit or vary the benchmark without touching
code. Validation errors are one line naming the file, the field and what would be valid.
"""

from __future__ import annotations

import importlib.resources
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_SUITE = "dclaw10.toml"
MAX_SUITE_BYTES = 2**20
GEOM_TYPES = ("box", "cylinder", "sphere", "polygon", "prism")
# Number of size values each geom type takes (half-extents, radii, half-heights).
_SIZE_LEN = {"box": 3, "cylinder": 2, "sphere": 1, "polygon": 2, "prism": 1}


class SuiteError(ValueError):
    """A suite file is missing, unreadable or violates the schema."""


@dataclass(frozen=True)
class GeomSpec:
    """One convex piece of a valve; `copies` > 1 repeats it rotated evenly about the hinge."""

    type: str
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    copies: int = 1
    sides: int = 0
    vertices: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class TaskSpec:
    """One valve-turning task: the tasks differ only in the valve's shape."""

    id: str
    shape: str
    geoms: tuple[GeomSpec, ...]

    @property
    def n_geoms(self) -> int:
        return sum(g.copies for g in self.geoms)


@dataclass(frozen=True)
class TimingSpec:
    physics_timestep: float
    substeps: int
    episode_steps: int

    @property
    def control_timestep(self) -> float:
        return self.physics_timestep * self.substeps


@dataclass(frozen=True)
class ClawSpec:
    """Three fingers of three hinge joints (base abduction, middle and tip flexion)."""

    mount_height: float
    mount_radius: float
    finger_angles_deg: tuple[float, float, float]
    link_lengths: tuple[float, float, float]
    link_radius: float
    tip_radius: float
    link_mass: float
    joint_ranges: tuple[tuple[float, float], ...]
    reset_pose: tuple[float, float, float]
    kp: float
    joint_damping: float
    armature: float
    max_joint_speed: float
    tip_friction: float
    reset_noise: float


@dataclass(frozen=True)
class ValveSpec:
    center_height: float
    hinge_damping: float
    mass: float
    friction: float
    start_angle: float
    target_angle: float


@dataclass(frozen=True)
class RewardSpec:
    """Weights of ROBEL's D'Claw turn reward; success is judged at the episode's end."""

    target_dist: float
    pose_diff: float
    joint_vel: float
    joint_vel_threshold: float
    bonus_small: float
    bonus_small_threshold: float
    bonus_big: float
    bonus_big_threshold: float
    success_threshold: float


@dataclass(frozen=True)
class Suite:
    name: str
    path: str
    timing: TimingSpec
    claw: ClawSpec
    valve: ValveSpec
    reward: RewardSpec
    tasks: dict[str, TaskSpec]
    orders: dict[str, tuple[str, ...]]

    def task(self, task_id: str) -> TaskSpec:
        if task_id not in self.tasks:
            raise SuiteError(
                f"unknown task {task_id!r} in suite {self.name!r}; valid: {', '.join(self.tasks)}"
            )
        return self.tasks[task_id]

    def check_order(self, order: list[str] | tuple[str, ...]) -> tuple[str, ...]:
        """Validate a user-given task order against this suite."""
        unknown = [t for t in order if t not in self.tasks]
        if unknown:
            raise SuiteError(
                f"task order names unknown task {unknown[0]!r}; valid: {', '.join(self.tasks)}"
            )
        if len(set(order)) != len(order):
            dup = next(t for t in order if list(order).count(t) > 1)
            raise SuiteError(f"task order repeats task {dup!r}; each task may appear once")
        if not order:
            raise SuiteError("task order is empty; name at least one task")
        return tuple(order)


@dataclass(frozen=True)
class Range:
    """A finite interval a suite value must lie in (NaN and infinities never do)."""

    lo: float
    hi: float
    lo_open: bool = False

    def __contains__(self, value: object) -> bool:
        if not isinstance(value, int | float) or not math.isfinite(value):
            return False
        return (self.lo < value if self.lo_open else self.lo <= value) and value <= self.hi

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"


# Physically sensible, generous bounds: wide enough for any real variation of the claw and
# valves, narrow enough that no value can hang the simulator or blow up memory.
POSITIVE_LENGTH, COORDINATE = Range(0, 1, lo_open=True), Range(-1, 1)  # metres
ANGLE, DEGREES = Range(-100, 100), Range(-360, 360)  # radians, degrees
WEIGHT, THRESHOLD = Range(-1e4, 1e4), Range(0, 100, lo_open=True)  # reward weights, thresholds
MAX_PIECES = 64  # copies, polygon sides, prism vertices
_ID = re.compile(r"[A-Za-z0-9_-]{1,32}")
_TEXT = re.compile(r"[^\x00-\x1f\x7f]{1,200}")
_PATTERN_MEANING = {_ID: "1 to 32 letters, digits, '_' or '-'",
                    _TEXT: "a non-empty line of at most 200 characters"}


class _Reader:
    """Typed access to a TOML table that reports errors as `file: field: problem`."""

    def __init__(self, file: str, table: dict[str, Any], path: str) -> None:
        self.file, self.table, self.path = file, table, path

    def fail(self, key: str, msg: str) -> SuiteError:
        where = f"{self.path}.{key}" if self.path else key
        return SuiteError(f"{self.file}: {where}: {msg}")

    def _get(self, key: str, default: Any) -> Any:
        if key in self.table:
            return self.table[key]
        if default is _REQUIRED:
            raise self.fail(key, "missing required field")
        return default

    def number(self, key: str, valid: Range, default: Any = None) -> float:
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"expected a number in {valid}, got {value!r}")
        if value not in valid:
            raise self.fail(key, f"must be in {valid}, got {value!r}")
        return float(value)

    def integer(self, key: str, valid: Range, default: Any = None) -> int:
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer in {valid}, got {value!r}")
        if value not in valid:
            raise self.fail(key, f"must be in {valid}, got {value!r}")
        return value

    def string(self, key: str, pattern: re.Pattern[str] = _TEXT) -> str:
        value = self._get(key, _REQUIRED)
        if not isinstance(value, str) or not pattern.fullmatch(value):
            raise self.fail(key, f"expected {_PATTERN_MEANING[pattern]}, got {value!r}")
        return value

    def numbers(self, key: str, length: int, valid: Range, default: Any = None
                ) -> tuple[float, ...]:
        value = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(value, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            raise self.fail(key, f"expected a list of {length} numbers in {valid}, "
                                 f"got {value!r}")
        if len(value) != length:
            raise self.fail(key, f"expected {length} numbers, got {len(value)}")
        if any(v not in valid for v in value):
            raise self.fail(key, f"every value must be in {valid}, got {value!r}")
        return tuple(float(v) for v in value)

    def sub(self, key: str) -> _Reader:
        value = self._get(key, _REQUIRED)
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table, got {type(value).__name__}")
        return _Reader(self.file, value, f"{self.path}.{key}" if self.path else key)

    def tables(self, key: str) -> list[_Reader]:
        value = self._get(key, _REQUIRED)
        if not isinstance(value, list) or not value or not all(isinstance(v, dict) for v in value):
            raise self.fail(key, "expected a non-empty array of tables ([[...]])")
        base = f"{self.path}.{key}" if self.path else key
        return [_Reader(self.file, v, f"{base}[{i}]") for i, v in enumerate(value)]


_REQUIRED = object()


def _parse_geom(r: _Reader) -> GeomSpec:
    gtype = r.string("type")
    if gtype not in GEOM_TYPES:
        raise r.fail("type", f"unknown geom type {gtype!r}; valid: {', '.join(GEOM_TYPES)}")
    size = r.numbers("size", _SIZE_LEN[gtype], POSITIVE_LENGTH)
    sides, vertices = 0, ()
    if gtype == "polygon":
        sides = r.integer("sides", Range(3, MAX_PIECES))
    if gtype == "prism":
        raw = r._get("vertices", _REQUIRED)
        if not isinstance(raw, list) or not 3 <= len(raw) <= MAX_PIECES or not all(
            isinstance(v, list) and len(v) == 2 and all(c in COORDINATE for c in v)
            and not any(isinstance(c, bool) for c in v)
            for v in raw
        ):
            raise r.fail("vertices", f"expected 3 to {MAX_PIECES} [x, y] points, each "
                                     f"coordinate in {COORDINATE}")
        vertices = tuple((float(x), float(y)) for x, y in raw)
        if not _is_convex_ccw(vertices):
            raise r.fail("vertices", "must form a convex polygon in counter-clockwise order "
                         "(split concave shapes into several convex prisms)")
    return GeomSpec(
        type=gtype,
        size=size,
        pos=r.numbers("pos", 3, COORDINATE, default=[0.0, 0.0, 0.0]),  # type: ignore[arg-type]
        yaw_deg=r.number("yaw_deg", DEGREES, 0.0),
        copies=r.integer("copies", Range(1, MAX_PIECES), 1),
        sides=sides,
        vertices=vertices,
    )


def _is_convex_ccw(points: tuple[tuple[float, float], ...]) -> bool:
    n = len(points)
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = points[i], points[(i + 1) % n], points[(i + 2) % n]
        if (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1) <= 0:
            return False
    return True


def _parse(file: str, data: dict[str, Any]) -> Suite:
    root = _Reader(file, data, "")
    t = root.sub("timing")
    timing = TimingSpec(
        physics_timestep=t.number("physics_timestep", Range(0, 0.1, lo_open=True)),
        substeps=t.integer("substeps", Range(1, 1000)),
        episode_steps=t.integer("episode_steps", Range(1, 10_000)),
    )
    claw = _parse_claw(root.sub("claw"))
    v = root.sub("valve")
    valve = ValveSpec(
        center_height=v.number("center_height", POSITIVE_LENGTH),
        hinge_damping=v.number("hinge_damping", Range(0, 1e3)),
        mass=v.number("mass", Range(0, 100, lo_open=True)),
        friction=v.number("friction", Range(0, 10, lo_open=True)),
        start_angle=v.number("start_angle", ANGLE),
        target_angle=v.number("target_angle", ANGLE),
    )
    w = root.sub("reward")
    reward = RewardSpec(
        target_dist=w.number("target_dist", WEIGHT),
        pose_diff=w.number("pose_diff", WEIGHT),
        joint_vel=w.number("joint_vel", WEIGHT),
        joint_vel_threshold=w.number("joint_vel_threshold", Range(0, 100)),
        bonus_small=w.number("bonus_small", WEIGHT),
        bonus_small_threshold=w.number("bonus_small_threshold", THRESHOLD),
        bonus_big=w.number("bonus_big", WEIGHT),
        bonus_big_threshold=w.number("bonus_big_threshold", THRESHOLD),
        success_threshold=w.number("success_threshold", Range(0, math.pi, lo_open=True)),
    )
    tasks = _parse_tasks(root)
    orders = _parse_orders(root.sub("orders"), tasks)
    if not orders:
        raise root.fail("orders", "define at least one task order")
    return Suite(
        name=root.string("name"), path=file, timing=timing, claw=claw, valve=valve,
        reward=reward, tasks=tasks, orders=orders,
    )


def _parse_claw(c: _Reader) -> ClawSpec:
    ranges = c._get("joint_ranges", _REQUIRED)
    if (not isinstance(ranges, list) or len(ranges) != 3
            or not all(isinstance(p, list) and len(p) == 2
                       and all(v in ANGLE and not isinstance(v, bool) for v in p)
                       and p[0] < p[1] for p in ranges)):
        raise c.fail("joint_ranges", f"expected 3 [low, high] pairs of numbers in {ANGLE} "
                     "with low < high (base, middle, tip)")
    claw = ClawSpec(
        mount_height=c.number("mount_height", POSITIVE_LENGTH),
        mount_radius=c.number("mount_radius", POSITIVE_LENGTH),
        finger_angles_deg=c.numbers("finger_angles_deg", 3, DEGREES),  # type: ignore[arg-type]
        link_lengths=c.numbers("link_lengths", 3, POSITIVE_LENGTH),  # type: ignore[arg-type]
        link_radius=c.number("link_radius", POSITIVE_LENGTH),
        tip_radius=c.number("tip_radius", POSITIVE_LENGTH),
        link_mass=c.number("link_mass", Range(0, 10, lo_open=True)),
        joint_ranges=tuple((float(lo), float(hi)) for lo, hi in ranges),
        reset_pose=c.numbers("reset_pose", 3, ANGLE),  # type: ignore[arg-type]
        kp=c.number("kp", Range(0, 1e4, lo_open=True)),
        joint_damping=c.number("joint_damping", Range(0, 1e3)),
        armature=c.number("armature", Range(0, 10)),
        max_joint_speed=c.number("max_joint_speed", Range(0, 100, lo_open=True)),
        tip_friction=c.number("tip_friction", Range(0, 10, lo_open=True)),
        reset_noise=c.number("reset_noise", Range(0, 1)),
    )
    for k, (q, (lo, hi)) in enumerate(zip(claw.reset_pose, claw.joint_ranges, strict=True)):
        if not lo <= q <= hi:
            raise c.fail("reset_pose", f"joint {k} value {q} lies outside its range [{lo}, {hi}]")
    return claw


def _parse_tasks(root: _Reader) -> dict[str, TaskSpec]:
    tasks: dict[str, TaskSpec] = {}
    for tr in root.tables("tasks"):
        task_id = tr.string("id", _ID)
        if task_id in tasks:
            raise tr.fail("id", f"duplicate task id {task_id!r}; ids must be unique")
        tasks[task_id] = TaskSpec(
            id=task_id, shape=tr.string("shape"),
            geoms=tuple(_parse_geom(g) for g in tr.tables("geoms")),
        )
    return tasks


def _parse_orders(o: _Reader, tasks: dict[str, TaskSpec]) -> dict[str, tuple[str, ...]]:
    orders: dict[str, tuple[str, ...]] = {}
    for name, order in o.table.items():
        if not _ID.fullmatch(name):
            raise o.fail(name, f"an order's name must be {_PATTERN_MEANING[_ID]}")
        if not isinstance(order, list) or not order or not all(isinstance(x, str) for x in order):
            raise o.fail(name, "expected a non-empty list of task ids")
        for x in order:
            if x not in tasks:
                raise o.fail(name, f"unknown task {x!r}; valid: {', '.join(tasks)}")
        if len(set(order)) != len(order):
            raise o.fail(name, "repeats a task; each task may appear once")
        orders[name] = tuple(order)
    return orders


def load_suite(path: str | Path | None = None) -> Suite:
    """Load and validate a suite file; None loads the shipped `dclaw10.toml`."""
    if path is None:
        resource = importlib.resources.files("lrlbench.tasks") / DEFAULT_SUITE
        text, file = resource.read_text(), DEFAULT_SUITE
    else:
        # The shipped suite is recorded by its bare name; a user's file of that name in the
        # working directory is recorded as ./dclaw10.toml, so a resume reloads the user's file.
        file = str(path)
        if file == DEFAULT_SUITE:
            file = f"./{file}"
        try:
            with Path(path).open("rb") as f:  # bounded: /dev/zero must not hang the tool
                raw = f.read(MAX_SUITE_BYTES + 1)
        except OSError as e:
            raise SuiteError(f"{file}: cannot read suite file ({e.strerror})") from None
        if len(raw) > MAX_SUITE_BYTES:
            raise SuiteError(f"{file}: not a suite file (larger than "
                             f"{MAX_SUITE_BYTES // 2**20} MiB; the shipped one is 4 KiB)")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise SuiteError(f"{file}: not a suite file (not UTF-8 text; a suite is TOML)"
                             ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SuiteError(f"{file}: not valid TOML ({e})") from None
    return _parse(file, data)
