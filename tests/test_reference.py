"""Refactors change no number: today's code reproduces, bit for bit, a smoke run of every method
and a short `lrlbench train` stored by `tests/data/make_reference.py` at the commit each file
names, on the CPU model that made it: `reference_smoke.json` (Intel, before the engine
refactor) and `reference_smoke-amd-epyc.json` (AMD, issue 16; every registered method).
Jobs whose computation was changed on purpose since are remade alone, each method with its
commit and reason (`made_by.remade`); in the Intel file, A-GEM and GEM when their past-task
losses became one batched pass (issue 13), then every method's smoke run when T0, which the
smoke preset runs, was enlarged (issue 16).
The Intel file's `lrlbench train` curve (T3) is still the pre-refactor one."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "data"))
import make_reference

_, MINE = make_reference.for_this_cpu()
REFERENCE = MINE or make_reference.references()[0][1]  # another CPU's: its tests skip


@pytest.fixture(scope="module")
def today(tmp_path_factory: pytest.TempPathFactory) -> dict:
    made_by = REFERENCE["made_by"]
    if MINE is None:
        pytest.skip(f"no reference was computed on this CPU ({make_reference.cpu_model()}); "
                    "floating point kernels differ between CPU models")
    return make_reference.make(tmp_path_factory.mktemp("reference"),
                               made_by["run"].split()[1:], made_by["train"].split()[1:])


@pytest.mark.slow
@pytest.mark.parametrize("job", sorted(REFERENCE["jobs"]))
def test_every_stored_number_of_every_method_is_unchanged(today: dict, job: str) -> None:
    assert job in today["jobs"], f"today's run has no job {job}"
    assert today["jobs"][job]["evaluations"] == REFERENCE["jobs"][job]["evaluations"]
    assert today["jobs"][job]["train_log"] == REFERENCE["jobs"][job]["train_log"]


@pytest.mark.slow
def test_single_task_training_curve_is_unchanged(today: dict) -> None:
    assert today["train"] == REFERENCE["train"]


def test_some_reference_covers_every_registered_method() -> None:
    from lrlbench.methods import registry

    registered = set(registry.available())
    covered = [{j.split("/")[0] for j in ref["jobs"]} for _, ref in make_reference.references()]
    assert all(methods <= registered for methods in covered)
    assert any(methods == registered for methods in covered), (
        "remake this CPU's reference with the new method: "
        "python tests/data/make_reference.py --only METHOD --why 'new method'")
