"""Write this CPU's `reference_smoke*.json`: every stored number of a smoke run of every
registered method, and of a short `lrlbench train`, as computed by the code of the commit the
file names.

`tests/test_reference.py` reruns the commands a file records on today's code and requires the
same numbers, bit for bit, on the CPU model that made it (floating point kernels differ between
models): `reference_smoke.json` was made on the Intel development machine before the engine
refactor (issue 11), `reference_smoke-amd-epyc.json` on the AMD one (issue 16). Rerun it only on
purpose (a change that is meant to change what a run computes), and say so in the changelog;
`--only` remakes just the named methods' jobs and records, per method, the commit and why:

    MUJOCO_GL=egl python tests/data/make_reference.py [--only agem,gem --why "..."]
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

from lrlbench.db.provenance import cpu_model
from lrlbench.methods import registry

HERE = Path(__file__).parent
TRAIN = ["train", "--task", "T3", "--steps", "300", "--eval-every", "100",
         "--eval-episodes", "1", "--random-steps", "100"]


def run_command(methods: list[str]) -> list[str]:
    """The smoke run of `methods`, as `lrlbench` arguments."""
    return ["run", *[a for m in methods for a in ("--algo", m)], "--preset", "smoke",
            "--workers", "2", "--experiment", "reference"]


def methods_of(reference: dict) -> list[str]:
    """The methods of the smoke run a reference records, in its command's order."""
    words = reference["made_by"]["run"].split()
    return [words[i + 1] for i, word in enumerate(words) if word == "--algo"]


def references() -> list[tuple[Path, dict]]:
    """Every stored reference file and its contents."""
    return [(p, json.loads(p.read_text())) for p in sorted(HERE.glob("reference_smoke*.json"))]


def for_this_cpu() -> tuple[Path, dict | None]:
    """The reference this machine's CPU made (None: none yet), and the file it lives in."""
    here = (platform.machine(), cpu_model())
    for path, ref in references():
        if (ref["made_by"]["machine"], ref["made_by"]["cpu"]) == here:
            return path, ref
    slug = re.sub(r"[^a-z0-9]+", "-", cpu_model().lower()).strip("-")
    return HERE / f"reference_smoke-{slug}.json", None


def lrlbench(*args: str, cwd: Path) -> None:
    subprocess.run([sys.executable, "-m", "lrlbench", *args], cwd=cwd, check=True,
                   capture_output=True, text=True)


def stored_numbers(db: Path) -> dict[str, dict[str, list]]:
    """Per job (method/order/seed): its evaluation rows and train-log rows, in a stable order."""
    con = sqlite3.connect(db)
    out: dict[str, dict[str, list]] = {}
    for job_id, method, order_id, seed in con.execute(
            "select id, method, order_id, seed from jobs order by id"):
        evals = con.execute(
            "select kind, trained_task_index, eval_task_index, eval_task_id, global_step, "
            "mean_return, std_return, success_rate, n_episodes from evaluations "
            "where job_id=? order by kind, trained_task_index, global_step, eval_task_index",
            (job_id,)).fetchall()
        log = con.execute("select global_step, task_index, metrics_json from train_log "
                          "where job_id=? order by global_step", (job_id,)).fetchall()
        out[f"{method}/{order_id}/{seed}"] = {
            "evaluations": [list(r) for r in evals],
            "train_log": [[s, t, json.loads(m)] for s, t, m in log]}
    con.close()
    return out


def train_curve(folder: Path) -> list[list[str]]:
    """`lrlbench train`'s curve.csv without its wall-clock column."""
    lines = (folder / "curve.csv").read_text().splitlines()
    header = lines[0].split(",")
    keep = [i for i, name in enumerate(header) if name != "wall_s"]
    return [[line.split(",")[i] for i in keep] for line in lines]


def make(work: Path, run: list[str], train: list[str]) -> dict:
    """The numbers of `lrlbench RUN` and `lrlbench TRAIN`, run in `work`."""
    lrlbench(*run, "--db", str(work / "runs.sqlite"), cwd=work)
    lrlbench(*train, "--out", str(work / "train"), cwd=work)
    return {"jobs": stored_numbers(work / "runs.sqlite"), "train": train_curve(work / "train")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma-separated methods whose jobs to remake")
    parser.add_argument("--why", help="why their numbers changed (required with --only)")
    args = parser.parse_args()
    if args.only and not args.why:
        parser.error("--only needs --why")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                            cwd=HERE).stdout.strip()
    target, stored = for_this_cpu()
    remade = args.only.split(",") if args.only else []
    if stored is not None and remade:  # its run, and any newly registered method named
        kept = methods_of(stored)
        run = run_command([*kept, *[m for m in remade if m not in kept]])
    elif remade:
        parser.error(f"--only remakes jobs of an existing reference; {target.name} has none")
    else:
        run = run_command(sorted(registry.available()))
    with tempfile.TemporaryDirectory() as tmp:
        numbers = make(Path(tmp), run, TRAIN)
    if stored is not None and remade:
        stored["made_by"]["run"] = " ".join(["lrlbench", *run])
        for job, values in numbers["jobs"].items():
            if job.split("/")[0] in remade:
                stored["jobs"][job] = values
        for method in remade:
            stored["made_by"].setdefault("remade", {})[method] = {"commit": commit,
                                                                  "why": args.why}
        numbers = stored
    else:
        numbers["made_by"] = {"commit": commit, "machine": platform.machine(),
                              "cpu": cpu_model(), "run": " ".join(["lrlbench", *run]),
                              "train": " ".join(["lrlbench", *TRAIN])}
    target.write_text(json.dumps(numbers, indent=0) + "\n")
    print(f"wrote {target} from {commit}")


if __name__ == "__main__":
    main()
