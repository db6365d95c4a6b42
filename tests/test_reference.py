"""Refactors change no number: today's code reproduces, bit for bit, a smoke run of every method
and a short `lrlbench train` stored before the engine refactor (`tests/data/reference_smoke.json`,
made by `tests/data/make_reference.py` at the commit it names). Jobs whose computation was
changed on purpose since are remade alone, each method with its commit and reason
(`made_by.remade`): A-GEM and GEM when their past-task losses became one batched pass (issue 13),
then every method's smoke run when T0, which the smoke preset runs, was enlarged (issue 16).
The `lrlbench train` curve (T3) is still the pre-refactor one."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "data"))
import make_reference

REFERENCE = json.loads((Path(__file__).parent / "data" / "reference_smoke.json").read_text())


@pytest.fixture(scope="module")
def today(tmp_path_factory: pytest.TempPathFactory) -> dict:
    made_by = REFERENCE["made_by"]
    if (platform.machine(), make_reference.cpu_model()) != (made_by["machine"], made_by["cpu"]):
        pytest.skip(f"the reference was computed on {made_by['cpu']} ({made_by['machine']}); "
                    "floating point kernels differ between CPU models")
    return make_reference.make(tmp_path_factory.mktemp("reference"))


@pytest.mark.slow
@pytest.mark.parametrize("job", sorted(REFERENCE["jobs"]))
def test_every_stored_number_of_every_method_is_unchanged(today: dict, job: str) -> None:
    assert job in today["jobs"], f"today's run has no job {job}"
    assert today["jobs"][job]["evaluations"] == REFERENCE["jobs"][job]["evaluations"]
    assert today["jobs"][job]["train_log"] == REFERENCE["jobs"][job]["train_log"]


@pytest.mark.slow
def test_single_task_training_curve_is_unchanged(today: dict) -> None:
    assert today["train"] == REFERENCE["train"]


def test_the_reference_covers_every_registered_method() -> None:
    from lrlbench.methods import registry

    assert {j.split("/")[0] for j in REFERENCE["jobs"]} >= set(make_reference.METHODS)
    assert set(make_reference.METHODS) <= set(registry.available())
