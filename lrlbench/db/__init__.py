"""The results database: experiments, jobs with fenced leases, evaluations (the p[i, j] rows).

This package owns everything stored and how it is read back. `connection` knows where a
database is (`database_url`, `sqlite_file`) and how to talk to it (engine, SQLite settings,
clock, the read-only identity check); `schema` and `migrate` create and upgrade it; `models`
are its tables; `experiments` creates and finds experiments ("named, else the latest");
`queue` is the job queue (claims, leases, attempts, fenced idempotent writes); `provenance`
says which code, libraries, machine and precision computed an attempt; `results` is the one
reader of what jobs computed (latest row wins, a job's provenance); `snapshot` copies a SQLite
file consistently while workers write to it. `Store` (`store`) is the thin facade a process
holds; `open_store` opens one for the command line.
"""

from lrlbench.db.connection import Fingerprint, one_line
from lrlbench.db.errors import (
    ConfigMismatchError,
    DatabaseError,
    IncompleteJobError,
    StoreError,
    StoreLostError,
    UnknownExperimentError,
)
from lrlbench.db.experiments import ExperimentRow
from lrlbench.db.models import SCHEMA_VERSION, EvalKind, JobState
from lrlbench.db.provenance import AttemptProvenance, Provenance
from lrlbench.db.queue import AttemptRow, ClaimedJob, EvalRow, JobRow, JobSpec, TrainRow
from lrlbench.db.results import ResultJob, StoredEvaluation
from lrlbench.db.store import Store, open_store

__all__ = [
    "SCHEMA_VERSION",
    "AttemptProvenance",
    "AttemptRow",
    "ClaimedJob",
    "ConfigMismatchError",
    "DatabaseError",
    "EvalKind",
    "EvalRow",
    "ExperimentRow",
    "Fingerprint",
    "IncompleteJobError",
    "JobRow",
    "JobSpec",
    "JobState",
    "Provenance",
    "ResultJob",
    "Store",
    "StoreError",
    "StoreLostError",
    "StoredEvaluation",
    "TrainRow",
    "UnknownExperimentError",
    "one_line",
    "open_store",
]
