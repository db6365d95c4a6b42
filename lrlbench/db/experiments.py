"""Experiments: created once with their config and provenance, found by name or as the latest.

`find_experiment` is the one "named, else the latest" lookup that `run`, `resume`, `status`
and `report` share.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Connection, select, update

from lrlbench.db.connection import Database
from lrlbench.db.errors import ConfigMismatchError, UnknownExperimentError
from lrlbench.db.models import Experiment
from lrlbench.db.provenance import Provenance


@dataclass(frozen=True)
class ExperimentRow:
    id: int
    name: str
    config: dict[str, Any]
    config_hash: str
    provenance: Provenance
    created_at: datetime

    @property
    def steps_per_task(self) -> int:
        """Environment steps per task (top-level since 0.2; inside `sac` before)."""
        return int(self.config.get("steps_per_task")
                   or self.config.get("sac", {})["steps_per_task"])


def get_or_create_experiment(db: Database, name: str, config: dict[str, Any], *,
                             force: bool = False, config_hash: str | None = None,
                             provenance: Provenance | None = None) -> int:
    """The id of experiment `name`, created with `config` if new.

    An existing one with another config hash is refused (resuming it would mix results of two
    setups) unless `force`, which replaces its config and keeps its jobs and results. The hash
    defaults to the sha256 of the canonical JSON of `config`; pass your own when parts of it
    (a file path, a lease) must not count. Provenance (default: collected now) is recorded at
    creation only; each attempt of a job records its own (`AttemptProvenance`).
    """
    config_json = _canonical_json(config)
    config_hash = config_hash or hashlib.sha256(config_json.encode()).hexdigest()
    prov = provenance or Provenance.collect()
    with db.engine.begin() as conn:
        conn.execute(db.insert(Experiment).values(
            name=name, config_json=config_json, config_hash=config_hash, git_sha=prov.git_sha,
            dirty=prov.dirty, versions_json=json.dumps(prov.versions, sort_keys=True),
            host=prov.host, created_at=db.sql_now(),
        ).on_conflict_do_nothing(index_elements=["name"]))
        row = conn.execute(select(Experiment.id, Experiment.config_json, Experiment.config_hash)
                           .where(Experiment.name == name)).one()
        if row.config_hash != config_hash:
            if not force:
                raise ConfigMismatchError(name, _differing_keys(json.loads(row.config_json),
                                                                json.loads(config_json)))
            conn.execute(update(Experiment).where(Experiment.id == row.id)
                         .values(config_json=config_json, config_hash=config_hash))
    return row.id


def find_experiment(db: Database, name: str | None = None) -> ExperimentRow:
    """Experiment `name`, or the latest created when None; UnknownExperimentError (naming the
    existing ones) when there is no such experiment or none at all."""
    with db.reader.begin() as conn:
        if name is None:
            found = conn.scalar(select(Experiment.id).order_by(Experiment.id.desc()).limit(1))
        else:
            found = conn.scalar(select(Experiment.id).where(Experiment.name == name))
        if found is None:
            raise UnknownExperimentError(name, experiment_names(db, conn), db.display_url)
        return _experiment(conn, found)


def experiment(db: Database, experiment_id: int) -> ExperimentRow:
    """Everything recorded about an experiment, provenance included."""
    with db.reader.begin() as conn:
        return _experiment(conn, experiment_id)


def experiment_names(db: Database, conn: Connection | None = None) -> list[str]:
    """Names in creation order."""
    if conn is not None:
        return list(conn.scalars(select(Experiment.name).order_by(Experiment.id)))
    with db.reader.begin() as own:
        return experiment_names(db, own)


def _experiment(conn: Connection, experiment_id: int) -> ExperimentRow:
    row = conn.execute(select(*Experiment.__table__.c)
                       .where(Experiment.id == experiment_id)).one_or_none()
    if row is None:
        raise ValueError(f"no experiment with id {experiment_id}")
    prov = Provenance(row.git_sha, row.dirty, json.loads(row.versions_json), row.host)
    return ExperimentRow(row.id, row.name, json.loads(row.config_json), row.config_hash, prov,
                         row.created_at)


def _canonical_json(config: dict[str, Any]) -> str:
    """Sorted keys, no whitespace: equal configs give equal text, hence equal hashes."""
    return json.dumps(config, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


def _differing_keys(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    missing = object()
    return sorted(k for k in old.keys() | new.keys() if old.get(k, missing) != new.get(k, missing))
