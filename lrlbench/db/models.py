"""Tables of the results database: experiments, their jobs, and every evaluation and log row.

The unique keys are what makes writes idempotent: a worker that replays a batch after a crash
inserts with "on conflict do nothing" against them, so a row can never be counted twice.
Timestamps are stored as naive UTC (`UTCDateTime`) so SQLite and PostgreSQL compare them alike.
"""

from __future__ import annotations

from datetime import UTC, datetime
from enum import StrEnum

from sqlalchemy import (
    BigInteger,
    DateTime,
    Dialect,
    Enum,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Bump with every migration in lrlbench/db/migrations/versions (revision "000N" is schema N).
SCHEMA_VERSION = 6

# The natural keys; the stores' on-conflict clauses name the same columns.
JOB_KEY = ("experiment_id", "method", "order_id", "seed")
EVALUATION_KEY = ("job_id", "kind", "trained_task_index", "global_step", "eval_task_index")
TRAIN_LOG_KEY = ("job_id", "global_step")
ATTEMPT_KEY = ("job_id", "attempt")
DRIFT_KEY = ("job_id", "task_index")


class JobState(StrEnum):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


class EvalKind(StrEnum):
    INITIAL = "initial"  # before any training (trained_task_index = −1)
    PERIODIC = "periodic"  # every eval_every steps during a task
    FINAL = "final"  # at the end of task i: the p[i, j] entries


def _str_enum(cls: type[StrEnum]) -> Enum:
    """A VARCHAR with a CHECK constraint storing the values, portable to any backend."""
    return Enum(cls, native_enum=False, create_constraint=True, length=16,
                values_callable=lambda e: [m.value for m in e], name=cls.__name__.lower())


class UTCDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes in, aware UTC out; stored naive so comparisons mean the same
    on SQLite (text) and PostgreSQL (timestamp)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value}: pass an aware (UTC) datetime")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    pass


class Meta(Base):
    """Key/value rows: `schema_version` and the `lrlbench_version` that created the file."""

    __tablename__ = "meta"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Experiment(Base):
    __tablename__ = "experiments"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    config_json: Mapped[str] = mapped_column(Text)  # canonical JSON (sorted keys)
    config_hash: Mapped[str] = mapped_column(String(64))  # sha256 of config_json
    git_sha: Mapped[str | None] = mapped_column(String(40))
    dirty: Mapped[bool]
    versions_json: Mapped[str] = mapped_column(Text)  # {"torch": "2.13.0", ...}
    host: Mapped[str] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)


class Job(Base):
    """One (method, order, seed) run. `attempt` grows at every claim and fences every write."""

    __tablename__ = "jobs"
    __table_args__ = (UniqueConstraint(*JOB_KEY, name="uq_jobs_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id"))
    method: Mapped[str] = mapped_column(String(64))
    order_id: Mapped[str] = mapped_column(String(64))  # "forward", "custom-1a2b3c", ...
    order_json: Mapped[str] = mapped_column(Text)  # ["T0", "T1", ...]
    seed: Mapped[int]
    state: Mapped[JobState] = mapped_column(_str_enum(JobState), index=True)
    attempt: Mapped[int]
    worker: Mapped[str | None] = mapped_column(String(255))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    task_index: Mapped[int]  # position in the order being trained (0 until it starts)
    step: Mapped[int]  # global environment step
    steps_per_s: Mapped[float | None] = mapped_column(Float)  # None until the first heartbeat
    checkpoint: Mapped[str | None] = mapped_column(Text)
    error: Mapped[str | None] = mapped_column(Text)  # message + traceback of the last failure
    # Schema 4: bytes the method keeps at the end of the sequence (memories, anchors, Fisher,
    # extra parameters: `Method.memory_bytes`), set when the job is done.
    method_bytes: Mapped[int | None] = mapped_column(BigInteger)


class Evaluation(Base):
    """Return on the task at position j of the order after training position i (p[i, j])."""

    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint(*EVALUATION_KEY, name="uq_evaluations_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"))
    kind: Mapped[EvalKind] = mapped_column(_str_enum(EvalKind))
    trained_task_index: Mapped[int]  # i; −1 for initial
    eval_task_index: Mapped[int]  # j
    eval_task_id: Mapped[str] = mapped_column(String(64))  # "T3"
    global_step: Mapped[int]
    mean_return: Mapped[float] = mapped_column(Float)
    std_return: Mapped[float] = mapped_column(Float)
    success_rate: Mapped[float] = mapped_column(Float)
    n_episodes: Mapped[int]
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)


class TrainLog(Base):
    __tablename__ = "train_log"
    __table_args__ = (UniqueConstraint(*TRAIN_LOG_KEY, name="uq_train_log_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"))
    global_step: Mapped[int]
    task_index: Mapped[int]
    metrics_json: Mapped[str] = mapped_column(Text)


class Attempt(Base):
    """One claim of a job (schema 2): who ran which attempt and when, so a job that moved
    between workers or cluster nodes (a crash, a Ray retry, a resume) shows its history, and
    (schema 3, 5) which code, libraries, machine, device and precision it ran with."""

    __tablename__ = "attempts"
    __table_args__ = (UniqueConstraint(*ATTEMPT_KEY, name="uq_attempts_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"))
    attempt: Mapped[int]
    worker: Mapped[str] = mapped_column(String(255))
    claimed_at: Mapped[datetime] = mapped_column(UTCDateTime)
    checkpoint: Mapped[str | None] = mapped_column(Text)  # what it resumed from; None: start
    # Schema 3: what computed the attempt (`provenance.AttemptProvenance`); NULL = unknown.
    lrlbench_version: Mapped[str | None] = mapped_column(String(32))
    git_sha: Mapped[str | None] = mapped_column(String(40))
    dirty: Mapped[bool | None]
    torch_version: Mapped[str | None] = mapped_column(String(64))
    mujoco_version: Mapped[str | None] = mapped_column(String(64))
    numpy_version: Mapped[str | None] = mapped_column(String(64))
    host: Mapped[str | None] = mapped_column(String(255))
    cpu: Mapped[str | None] = mapped_column(String(255))
    device: Mapped[str | None] = mapped_column(String(32))
    precision: Mapped[str | None] = mapped_column(String(16))
    # Schema 4: what the attempt cost, set when it ends (NULL: it died, or before schema 4).
    wall_s: Mapped[float | None] = mapped_column(Float)
    env_steps: Mapped[int | None]  # steps this attempt took (schema 6: NULL if it resumed
    # before schema 6, which counted from 0 instead of from where it resumed)
    peak_rss_bytes: Mapped[int | None] = mapped_column(BigInteger)
    # Schema 5: dm-control builds the tasks' MJCF, so it shapes the physics too (NULL: unknown).
    dm_control_version: Mapped[str | None] = mapped_column(String(64))


class PolicyDrift(Base):
    """Schema 4: how far task j's policy moved from the end of task j to the end of the
    sequence, on fixed states of task j (`lrlbench.runner.drift`)."""

    __tablename__ = "policy_drift"
    __table_args__ = (UniqueConstraint(*DRIFT_KEY, name="uq_policy_drift_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int] = mapped_column(ForeignKey("jobs.id"))
    task_index: Mapped[int]
    task_id: Mapped[str] = mapped_column(String(64))
    kl: Mapped[float] = mapped_column(Float)
    action_distance: Mapped[float] = mapped_column(Float)
    n_states: Mapped[int]
