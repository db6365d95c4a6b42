"""Issue 12, as an adversarial user tries it: bad values, hostile files and faults under a
running experiment, on real processes and real files. Each case ends in one line and a
documented exit code, with nothing written that should not be, or it is a regression test of
what already held (concurrent runs, a malicious pickle, a checkpoint of another job)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import dump, final_matrices, lrlbench, rows

from lrlbench.db import SCHEMA_VERSION, EvalKind, EvalRow, JobSpec, JobState, Store
from lrlbench.runner import checkpoint

SMOKE = ["--algo", "random", "--preset", "smoke", "--workers", "1"]
LONG = ["--algo", "sac", "--preset", "smoke", "--workers", "1", "--steps-per-task", "4000"]


def one_line_error(result: subprocess.CompletedProcess[str], code: int, needle: str) -> None:
    assert result.returncode == code, result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def start(*args: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "lrlbench", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd, start_new_session=True)


def wait_for(db: Path, query: str, proc: subprocess.Popen[str], timeout: float = 180) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if rows(db, query):
                return
        except Exception:  # no file or no tables yet
            pass
        time.sleep(0.1)
    raise AssertionError(f"never true: {query}")


# -- 4. values checked before anything is written or spawned ------------------------------------

@pytest.mark.parametrize(("args", "needle"), [
    (["--lease-seconds", "-5"], "--lease-seconds must be a finite number ≥ 1, got -5"),
    (["--lease-seconds", "nan"], "--lease-seconds must be a finite number ≥ 1, got nan"),
    (["--lease-seconds", "inf"], "--lease-seconds must be a finite number ≥ 1, got inf"),
    (["--lease-seconds", "0.5"], "--lease-seconds must be a finite number ≥ 1, got 0.5"),
    (["--experiment", "../../x"], "a name is 1 to 64 letters"),
    (["--experiment", "/tmp/abs"], "a name is 1 to 64 letters"),
    (["--experiment", ".hidden"], "not starting with '.'"),
    (["--experiment", "x" * 65], "a name is 1 to 64 letters"),
    (["--set", "sac.buffer_capacity=1000000000"], "more than this machine's"),
    (["--set", "sac.actor_lr=inf"], "actor_lr"),
])
def test_bad_values_refused_before_anything_is_written(tmp_path: Path, args: list[str],
                                                       needle: str) -> None:
    db = tmp_path / "runs.sqlite"
    one_line_error(lrlbench("run", *SMOKE, "--db", str(db), *args, cwd=tmp_path), 2, needle)
    assert list(tmp_path.iterdir()) == []  # no database, no checkpoint folder


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_device_without_cuda_is_one_line(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    result = lrlbench("run", *SMOKE, "--db", str(db), "--set", "sac.device=cuda", cwd=tmp_path)
    one_line_error(result, 2, "sac.device = 'cuda', but this machine has 0 CUDA device(s)")
    assert not db.exists()


@pytest.mark.parametrize("db", [":memory:", "sqlite://", "sqlite:///:memory:"])
def test_in_memory_database_refused_saying_why(tmp_path: Path, db: str) -> None:
    one_line_error(lrlbench("run", *SMOKE, "--db", db, cwd=tmp_path), 2,
                   "exists only inside one process, and the jobs run in worker processes")


def test_lease_checked_by_resume_too(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    one_line_error(lrlbench("resume", "--db", str(db), "--lease-seconds", "-5"), 2,
                   "--lease-seconds")
    assert not db.exists()


def test_workers_capped_with_a_note(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    result = lrlbench("run", *SMOKE[:-1], "1000", "--db", str(db), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "--workers 1000 capped at 1" in result.stdout
    assert rows(db, "select count(distinct worker) from attempts") == [(1,)]


# -- 5. reading or continuing never creates or rewrites a database ----------------------------

@pytest.mark.parametrize("command", [["status"], ["resume"], ["report", "--table"]])
def test_missing_database_is_not_created(tmp_path: Path, command: list[str]) -> None:
    db = tmp_path / "typo.sqlite"
    one_line_error(lrlbench(*command, "--db", str(db), cwd=tmp_path), 2, "no database at")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", [["status"], ["resume"], ["report", "--table"]])
def test_zero_byte_file_is_left_as_it_is(tmp_path: Path, command: list[str]) -> None:
    db = tmp_path / "empty.sqlite"
    db.touch()
    one_line_error(lrlbench(*command, "--db", str(db), cwd=tmp_path), 2, "holds no lrlbench")
    assert db.stat().st_size == 0 and sorted(p.name for p in tmp_path.iterdir()) == [db.name]


# -- 7. integrity and identity on open -----------------------------------------------------------

@pytest.fixture(scope="module")
def finished_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished smoke experiment (`random`), folded back into one file."""
    folder = tmp_path_factory.mktemp("finished")
    db = folder / "runs.sqlite"
    assert lrlbench("run", *SMOKE, "--seeds", "2", "--db", str(db)).returncode == 0
    sqlite3.connect(db).execute("PRAGMA wal_checkpoint(TRUNCATE)").close()
    return db


def test_foreign_database_with_a_meta_table_is_refused_unchanged(tmp_path: Path) -> None:
    db = tmp_path / "other.sqlite"
    with sqlite3.connect(db) as con:
        con.execute("create table meta (key text primary key, value text)")
        con.execute("insert into meta values ('schema_version', '3'), ('owner', 'someone')")
        con.execute("create table notes (body text)")
    before = digest(db)
    for command in (["run", *SMOKE], ["status"], ["resume"], ["report", "--table"],
                    ["db", "upgrade"]):
        one_line_error(lrlbench(*command, "--db", str(db), cwd=tmp_path), 2,
                       "not an lrlbench database")
    assert digest(db) == before


def test_random_bytes_over_a_page_are_refused_unchanged(tmp_path: Path,
                                                       finished_db: Path) -> None:
    db = tmp_path / "runs.sqlite"
    shutil.copy(finished_db, db)
    data = bytearray(db.read_bytes())
    page = 4096
    assert len(data) >= 4 * page
    data[2 * page:3 * page] = np.random.default_rng(0).bytes(page)
    db.write_bytes(bytes(data))
    before = digest(db)
    for command in (["run", *SMOKE], ["status"], ["resume"], ["report", "--table"]):
        result = lrlbench(*command, "--db", str(db), cwd=tmp_path)
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert digest(db) == before


def test_database_without_the_marker_is_marked_by_run(tmp_path: Path, finished_db: Path
                                                      ) -> None:
    """Databases made before the marker existed are recognised by their tables, and marked."""
    db = tmp_path / "runs.sqlite"
    shutil.copy(finished_db, db)
    with sqlite3.connect(db) as con:
        con.execute("delete from meta where key = 'application'")
    assert lrlbench("status", "--db", str(db)).returncode == 0
    assert rows(db, "select value from meta where key = 'application'") == []  # read-only
    assert lrlbench("run", *SMOKE, "--seeds", "2", "--db", str(db)).returncode == 0
    assert rows(db, "select value from meta where key = 'application'") == [("lrlbench",)]


# -- 6. db upgrade when the recorded schema and the tables disagree ------------------------------

@pytest.mark.parametrize(("recorded", "revision", "says"), [
    ("2", None, f"meta.schema_version says 2 but its tables are those of schema {SCHEMA_VERSION}"),
    # Schema 6 changed data, not tables: a current file edited to say 5 is still refused.
    ("5", None, f"meta.schema_version says 5 but its tables are those of schema {SCHEMA_VERSION}"),
    (str(SCHEMA_VERSION), "0000",
     f"its alembic revision 0000 disagrees with its tables and meta.schema_version (schema "
     f"{SCHEMA_VERSION}); it was changed outside lrlbench, so nothing was changed: restore a "
     f"backup, or set alembic_version back to {SCHEMA_VERSION:04d}"),
])
def test_upgrade_refuses_a_hand_edited_schema_row(tmp_path: Path, finished_db: Path,
                                                  recorded: str, revision: str | None,
                                                  says: str) -> None:
    db = tmp_path / "runs.sqlite"
    shutil.copy(finished_db, db)
    with sqlite3.connect(db) as con:
        con.execute("update meta set value = ? where key = 'schema_version'", (recorded,))
        if revision is not None:
            con.execute("update alembic_version set version_num = ?", (revision,))
    before = dump(f"sqlite:///{db}")
    result = lrlbench("db", "upgrade", "--db", str(db))
    one_line_error(result, 2, says)
    assert dump(f"sqlite:///{db}") == before and not list(tmp_path.glob("*.bak"))


# -- 1. done only with every final evaluation ---------------------------------------------------

def test_job_without_its_final_evaluations_is_failed_not_done(db_url: str) -> None:
    from lrlbench.db import IncompleteJobError

    store = Store(db_url)
    store.init_schema()
    eid = store.get_or_create_experiment("e", {})
    store.add_jobs(eid, [JobSpec("sac", "forward", ("T0", "T3"), 0)])
    job = store.claim_job(eid, "w", 60.0)
    assert job is not None
    final = [EvalRow(EvalKind.FINAL, 0, j, t, 10, 1.0, 0.0, 0.0, 1)
             for j, t in enumerate(job.order)]
    assert store.write_evaluations(job.id, job.attempt, final)  # task 0's row only
    with pytest.raises(IncompleteJobError, match="2 of its 2×2 final evaluations"):
        store.finish_job(job.id, job.attempt)
    (row,) = store.jobs(eid)
    assert row.state == JobState.FAILED and "2 of its 2×2" in (row.error or "")
    assert store.retry_failed(eid) == 1
    again = store.claim_job(eid, "w", 60.0)
    assert again is not None
    assert store.write_evaluations(again.id, again.attempt, [
        EvalRow(EvalKind.FINAL, 1, j, t, 20, 2.0, 0.0, 0.0, 1) for j, t in enumerate(job.order)])
    assert store.finish_job(again.id, again.attempt)
    assert store.jobs(eid)[0].state == JobState.DONE
    store.close()


# -- 3. exit codes ------------------------------------------------------------------------------

def test_every_job_failing_exits_3(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    folder = tmp_path / "runs.sqlite.checkpoints"
    folder.mkdir()
    (folder / "blocked").write_text("a file where the experiment's checkpoint folder goes")
    result = lrlbench("run", *SMOKE, "--experiment", "blocked", "--db", str(db), cwd=tmp_path)
    assert result.returncode == 3, result.stdout + result.stderr
    assert "some jobs failed" in result.stdout and "Traceback" not in result.stderr
    assert rows(db, "select state from jobs") == [("failed",)]
    again = lrlbench("run", *SMOKE, "--experiment", "blocked", "--db", str(db), cwd=tmp_path)
    assert again.returncode == 3 and "nothing to do" in again.stdout  # still not all finished


# -- 2. the database deleted or replaced under a running experiment -----------------------------

@pytest.mark.parametrize("how", ["deleted", "replaced", "immutable"])
def test_database_lost_under_a_run_exits_5(tmp_path: Path, finished_db: Path, how: str) -> None:
    """The parent once died of SIGBUS on an immutable database (SQLite maps its -shm file)."""
    db = tmp_path / "runs.sqlite"
    proc = start("run", *LONG, "--db", str(db), cwd=tmp_path)
    wait_for(db, "select 1 from jobs where state = 'running' and step > 0", proc)
    files = [Path(f"{db}{suffix}") for suffix in ("", "-wal", "-shm")]
    if how == "immutable":
        if subprocess.run(["chattr", "+i", *map(str, files)]).returncode != 0:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.skip("chattr +i does not work here")
    else:
        for file in files:
            file.unlink(missing_ok=True)
    if how == "replaced":
        shutil.copy(finished_db, db)  # another lrlbench database at the same path
    try:
        out, err = proc.communicate(timeout=120)
    finally:
        if how == "immutable":
            subprocess.run(["chattr", "-i", *map(str, files)], check=True)
    assert proc.returncode == 5, out + err
    assert {"deleted": "was deleted", "replaced": "was replaced",
            "immutable": "became read-only or immutable"}[how] in out
    assert "Traceback" not in out + err
    if how == "deleted":
        assert not db.exists()  # nothing created it again
    elif how == "replaced":
        assert rows(db, "select count(*) from jobs") == [(2,)]  # the other database, untouched


def test_full_disk_is_one_line_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        db = disk / "runs.sqlite"
        result = lrlbench("run", *LONG[:-1], "2000", "--db", str(db), cwd=tmp_path)
        assert result.returncode in (3, 5), result.stdout + result.stderr
        assert re.search(r"No space left|disk is full", result.stdout + result.stderr), (
            result.stdout + result.stderr)
        assert "Traceback" not in result.stdout + result.stderr
        assert not list(disk.rglob("*.tmp"))
        con = sqlite3.connect(db)
        assert con.execute("PRAGMA quick_check").fetchall() == [("ok",)]  # nothing corrupted
        con.close()
    finally:
        subprocess.run(["umount", "--lazy", str(disk)], check=True)


# -- 9. a dead worker is reported by status ------------------------------------------------------

def test_status_says_a_running_jobs_worker_is_gone(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    store = Store(f"sqlite:///{db}")
    store.init_schema()
    eid = store.get_or_create_experiment("e", {"steps_per_task": 100})
    store.add_jobs(eid, [JobSpec("sac", "forward", ("T0",), s) for s in (0, 1)])
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    assert store.claim_job(eid, f"{socket.gethostname()}:{dead}", 600.0) is not None
    assert store.claim_job(eid, "elsewhere:1", 1.0) is not None
    store.close()
    time.sleep(1.5)
    result = lrlbench("status", "--db", str(db), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"job 1: worker pid {dead} is gone" in result.stdout
    assert "job 2: lease expired" in result.stdout


# -- 10. what already held, kept --------------------------------------------------------------

def test_two_runs_racing_on_one_database_run_each_job_once(tmp_path: Path) -> None:
    db = tmp_path / "runs.sqlite"
    args = ["run", "--algo", "random", "--algo", "sac", "--preset", "smoke", "--seeds", "2",
            "--workers", "1", "--db", str(db)]
    procs = [start(*args, cwd=tmp_path) for _ in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, out + err
    assert rows(db, "select state, attempt from jobs") == [("done", 1)] * 4
    assert rows(db, "select count(*) from evaluations where kind = 'final'") == [(16,)]


class Exploit:
    """Unpickling this runs `touch <marker>`."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_as_a_checkpoint_is_never_executed(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    identity = checkpoint.Identity("0" * 32, "e", 1, "h", "sac", ("T0",), 0)
    bare = tmp_path / "bare.pt"
    bare.write_bytes(pickle.dumps({"agent": Exploit(marker)}))
    framed = tmp_path / "framed.pt"  # a valid header and checksum around the same payload
    checkpoint.save(framed, {"x": torch.zeros(1)}, identity, 1)
    header = framed.read_bytes().split(b"\n")[1]
    payload = pickle.dumps({"agent": Exploit(marker)})
    fields = json.loads(header)
    fields.update(bytes=len(payload), sha256=hashlib.sha256(payload).hexdigest())
    framed.write_bytes(checkpoint.MAGIC + json.dumps(fields).encode() + b"\n"
                       + payload)
    for path in (bare, framed):
        with pytest.raises(checkpoint.CheckpointError) as excinfo:
            checkpoint.load(path, identity, 2)
        assert len(str(excinfo.value).splitlines()) == 1
    assert not marker.exists()


# -- 11. a checkpoint of another job, or of another database, restarts the job ---------------

CHECKPOINTED = ["--algo", "sac", "--preset", "smoke", "--workers", "1", "--seeds", "2",
                "--steps-per-task", "640", "--lease-seconds", "2"]


def interrupt_at(db: Path, job_id: int, shared: Path, cwd: Path) -> None:
    """Run the two-seed grid until job `job_id` has passed a mid-task checkpoint; Ctrl-C."""
    proc = start("run", *CHECKPOINTED, "--db", str(db), "--checkpoint-dir", str(shared),
                 cwd=cwd)
    wait_for(db, f"select 1 from jobs where id = {job_id} and checkpoint is not null and "
                 "state = 'running' and step >= 300", proc)
    os.killpg(proc.pid, signal.SIGINT)
    proc.communicate(timeout=120)
    assert proc.returncode == 130


def checkpoint_of(db: Path, job_id: int) -> Path:
    return Path(rows(db, f"select checkpoint from jobs where id = {job_id}")[0][0])


@pytest.mark.slow
def test_copied_checkpoints_restart_their_job_to_the_uninterrupted_numbers(tmp_path: Path
                                                                          ) -> None:
    shared = tmp_path / "checkpoints"  # one --checkpoint-dir for three databases
    reference = tmp_path / "reference.sqlite"
    assert lrlbench("run", *CHECKPOINTED, "--db", str(reference), "--checkpoint-dir",
                    str(shared), cwd=tmp_path).returncode == 0

    seeds = tmp_path / "seeds.sqlite"  # job 1's checkpoint copied over job 2's (seed 1)
    interrupt_at(seeds, 2, shared, tmp_path)
    assert checkpoint_of(seeds, 1).parent.parent != checkpoint_of(reference, 1).parent.parent
    shutil.copy(checkpoint_of(seeds, 1), checkpoint_of(seeds, 2))

    other = tmp_path / "other.sqlite"  # the reference database's finished job 1 over job 1's
    interrupt_at(other, 1, shared, tmp_path)
    shutil.copy(checkpoint_of(reference, 1), checkpoint_of(other, 1))

    for db, job_id in ((seeds, 2), (other, 1)):
        resumed = lrlbench("resume", "--db", str(db), "--workers", "1", "--lease-seconds", "2",
                           cwd=tmp_path)
        assert resumed.returncode == 0, resumed.stdout + resumed.stderr
        restarts = [line for line in resumed.stderr.splitlines() if "restarts from scratch"
                    in line]
        assert len(restarts) == 1 and f"job {job_id} restarts" in restarts[0], resumed.stderr
        assert rows(db, "select state from jobs") == [("done",), ("done",)]
        expected = final_matrices(reference)
        for key, p in final_matrices(db).items():
            np.testing.assert_array_equal(p, expected[key])


@pytest.mark.slow
def test_resume_refuses_a_checkpoint_of_other_method_settings_in_one_line(tmp_path: Path
                                                                          ) -> None:
    """A method's defaults are not in the protocol's hash: a checkpoint made under other
    defaults is refused before any worker starts, naming the job, and is left in place."""
    db = tmp_path / "runs.sqlite"
    interrupt_at(db, 1, tmp_path / "checkpoints", tmp_path)
    path = checkpoint_of(db, 1)
    header, payload = path.read_bytes()[len(checkpoint.MAGIC):].split(b"\n", 1)
    state = torch.load(io.BytesIO(payload), weights_only=True)
    state["agent"]["method_config"] = {"reg_coef": 1.0}  # as from an lrlbench of other defaults
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getvalue()
    fields = json.loads(header)
    fields.update(bytes=len(payload), sha256=hashlib.sha256(payload).hexdigest())
    path.write_bytes(checkpoint.MAGIC + json.dumps(fields).encode() + b"\n" + payload)
    kept = digest(path)
    jobs = rows(db, "select id, state, step, checkpoint from jobs order by id")
    resumed = lrlbench("resume", "--db", str(db), "--workers", "1", cwd=tmp_path)
    one_line_error(resumed, 2, "job 1 (sac): checkpoint's sac settings differ")
    assert digest(path) == kept
    assert rows(db, "select id, state, step, checkpoint from jobs order by id") == jobs
