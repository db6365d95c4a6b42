"""Copies of an experiment's results for the trackers people use; the database stays the record.

Every job becomes one run: its config (the experiment's stored protocol, flattened to dotted
keys, and the job's method, order and seed) as parameters; its evaluations as scalars
`eval/<task>/return` and `eval/<task>/success` on the training axis the reports use (initial
at 0, periodic at their step, the final one after position i at (i + 1) · steps_per_task; the
multitask upper bound's at their step), the latest of a twice-written evaluation winning; its
training log as `train/<metric>` at its global step.

Exporting twice gives the same copy: CSV files are rewritten; a TensorBoard run directory
holds one event file, replaced; an MLflow run is found again by its `lrlbench.job` tag and
only the values it lacks are logged. TensorBoard and MLflow are optional extras: without
one, `ExportError` names the `pip install` to run.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lrlbench.db import StoreError, open_store
from lrlbench.db.results import evaluations, result_jobs, train_log
from lrlbench.report.frames import MULTITASK

TARGETS = ("csv", "tensorboard", "mlflow")


class ExportError(Exception):
    """The export cannot run (a missing extra, no database); one line for the CLI."""


@dataclass(frozen=True)
class JobExport:
    """One job as every backend writes it: parameters and (tag, step, value) scalars."""

    job_id: int
    name: str
    params: dict[str, str]
    scalars: list[tuple[str, int, float]]


def flatten(config: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested config → {"sac.lr": "0.0003", ...}; lists and scalars as JSON text."""
    out: dict[str, str] = {}
    for key, value in sorted(config.items()):
        if isinstance(value, dict):
            out |= flatten(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value if isinstance(value, str) else json.dumps(value)
    return out


def collect(db: str, experiment: str | None = None) -> tuple[str, list[JobExport]]:
    """The experiment's name and every job's parameters and scalars."""
    try:
        store = open_store(db, create=False)
    except StoreError as e:
        raise ExportError(str(e)) from None
    try:
        found = store.find_experiment(experiment)
        jobs = result_jobs(store, found.id)
        rows = evaluations(store, experiment_id=found.id)
        logs = train_log(store, found.id)
    except StoreError as e:
        raise ExportError(str(e)) from None
    finally:
        store.close()
    span = found.steps_per_task
    single = {j.id for j in jobs if j.method == MULTITASK}
    latest = {}
    for r in rows:  # by job then id: the last written of (job, kind, i, j, x) wins
        x = r.global_step
        if r.kind == "initial":
            x = 0
        elif r.kind == "final" and r.job_id not in single:
            x = (r.trained_task_index + 1) * span
        latest[(r.job_id, x, r.eval_task_id, r.kind)] = (r.mean_return, r.success_rate)
    scalars: dict[int, list[tuple[str, int, float]]] = {j.id: [] for j in jobs}
    for (job, x, task, _), (ret, success) in sorted(latest.items(), key=lambda kv: kv[0][:2]):
        scalars[job] += [(f"eval/{task}/return", x, ret), (f"eval/{task}/success", x, success)]
    for log in logs:
        scalars[log.job_id] += [(f"train/{k}", log.global_step, float(v))
                                for k, v in sorted(log.metrics.items())]
    base = flatten(found.config)
    out = [JobExport(j.id, f"job-{j.id}-{j.method}-{j.order_id}-s{j.seed}",
                     base | {"job.id": str(j.id), "job.method": j.method,
                             "job.order_id": j.order_id, "job.order": json.dumps(list(j.order)),
                             "job.seed": str(j.seed), "job.state": j.state.value,
                             "experiment": found.name, "config_hash": found.config_hash},
                     _deduplicated(scalars[j.id])) for j in jobs]
    return found.name, out


def _deduplicated(scalars: list[tuple[str, int, float]]) -> list[tuple[str, int, float]]:
    """One value per (tag, step): the last; the initial and a final can share step 0."""
    return list({(tag, step): (tag, step, v) for tag, step, v in scalars}.values())


def export_csv(experiment: str, jobs: list[JobExport], directory: Path) -> list[Path]:
    """DIR/<experiment>/params.csv (long: job_id, key, value) and scalars.csv (job_id, tag,
    step, value), rewritten on every export."""
    folder = directory / experiment
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / "params.csv", folder / "scalars.csv"]
    with paths[0].open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["job_id", "key", "value"])
        writer.writerows((j.job_id, k, v) for j in jobs for k, v in j.params.items())
    with paths[1].open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["job_id", "tag", "step", "value"])
        writer.writerows((j.job_id, *s) for j in jobs for s in j.scalars)
    return paths


def export_tensorboard(experiment: str, jobs: list[JobExport], directory: Path) -> list[Path]:
    """One run directory per job, DIR/<experiment>/<job name>/, its one event file replaced;
    the parameters as a JSON text summary `config`."""
    try:
        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
        from tensorboard.compat.proto.tensor_pb2 import TensorProto
        from tensorboard.summary.writer.event_file_writer import EventFileWriter
    except ImportError:
        raise ExportError(_missing("tensorboard")) from None
    paths = []
    for job in jobs:
        run = directory / experiment / job.name
        run.mkdir(parents=True, exist_ok=True)
        for old in run.glob("events.out.tfevents.*"):
            old.unlink()
        writer = EventFileWriter(str(run))
        text = Summary.Value(tag="config", metadata=SummaryMetadata(
            plugin_data=SummaryMetadata.PluginData(plugin_name="text")),
            tensor=TensorProto(dtype=7, string_val=[json.dumps(job.params).encode()]))  # string
        writer.add_event(Event(wall_time=0.0, step=0, summary=Summary(value=[text])))
        for tag, step, value in job.scalars:
            writer.add_event(Event(wall_time=0.0, step=step, summary=Summary(
                value=[Summary.Value(tag=tag, simple_value=value)])))
        writer.close()
        paths.append(run)
    return paths


def export_mlflow(experiment: str, jobs: list[JobExport], uri: str) -> list[str]:
    """An MLflow experiment `lrlbench/<experiment>` with one run per job (tag `lrlbench.job`);
    a run exported before gets only the values it lacks. Returns the run ids."""
    try:
        from mlflow.entities import Metric, Param
        from mlflow.tracking import MlflowClient
    except ImportError:
        raise ExportError(_missing("mlflow")) from None
    client = MlflowClient(tracking_uri=uri)
    name = f"lrlbench/{experiment}"
    found = client.get_experiment_by_name(name)
    exp_id = found.experiment_id if found else client.create_experiment(name)
    ids = []
    for job in jobs:
        tag = f"{job.params['config_hash']}/{job.job_id}"
        runs = client.search_runs([exp_id], f"tags.`lrlbench.job` = '{tag}'")
        run = runs[0] if runs else client.create_run(exp_id, tags={"lrlbench.job": tag},
                                                     run_name=job.name)
        have = {(k, m.step, m.value) for k in run.data.metrics
                for m in client.get_metric_history(run.info.run_id, k)}
        params = [Param(k, v) for k, v in job.params.items() if k not in run.data.params]
        metrics = [Metric(t, v, 0, s) for t, s, v in job.scalars if (t, s, v) not in have]
        for batch in _chunks(params, 100):
            client.log_batch(run.info.run_id, params=batch)
        for batch in _chunks(metrics, 1000):
            client.log_batch(run.info.run_id, metrics=batch)
        ids.append(run.info.run_id)
    return ids


def _chunks(items: list[Any], size: int) -> Iterator[list[Any]]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


def _missing(extra: str) -> str:
    return f"--to {extra} needs the {extra} extra: pip install 'lrlbench[{extra}]'"
