"""`--precision fp32|bf16|auto`: decided once, stored concrete, part of the protocol hash."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from lrlbench.envs import load_suite
from lrlbench.runner.experiment import ExperimentError, build_protocol, load_presets
from lrlbench.sac import precision
from lrlbench.sac.precision import cpu_flags, resolve_precision

X86 = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f {extra}\n\nprocessor\t: 1\n"
ARM = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd sve {extra}\n"


@pytest.mark.parametrize(("text", "native"), [
    (X86.format(extra="avx512_bf16"), True), (X86.format(extra="amx_bf16 amx_tile"), True),
    (X86.format(extra=""), False), (ARM.format(extra="bf16 i8mm"), True),
    (ARM.format(extra=""), False)])
def test_native_bf16_is_read_from_the_cpu_flags(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               text: str, native: bool) -> None:
    info = tmp_path / "cpuinfo"
    info.write_text(text)
    monkeypatch.setattr(precision, "cpu_flags", lambda: cpu_flags(info))
    assert resolve_precision("auto", "cpu") == ("bf16" if native else "fp32")
    # A concrete choice is never second-guessed.
    assert resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu") == "bf16"


def test_no_cpuinfo_means_no_flags_and_fp32(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                            ) -> None:
    assert cpu_flags(tmp_path / "missing") == frozenset()
    monkeypatch.setattr(precision, "cpu_flags", lambda: cpu_flags(tmp_path / "missing"))
    assert resolve_precision("auto", "cpu") == "fp32"


@pytest.mark.parametrize("native", [True, False])
def test_auto_is_stored_as_the_precision_it_chose(monkeypatch: pytest.MonkeyPatch,
                                                  native: bool) -> None:
    monkeypatch.setattr(precision, "native_bf16", lambda device: native)
    suite, smoke = load_suite(), load_presets()["smoke"]
    auto = build_protocol(suite, smoke, {"sac": {"precision": "auto"}}, None)
    chosen = "bf16" if native else "fp32"
    assert auto.sac.precision == chosen and auto.to_dict()["sac"]["precision"] == chosen
    same = build_protocol(suite, smoke, {"sac": {"precision": chosen}}, None)
    assert auto.config_hash() == same.config_hash()


def test_precision_is_part_of_the_protocol_hash() -> None:
    suite, smoke = load_suite(), load_presets()["smoke"]
    fp32 = build_protocol(suite, smoke, {}, None)
    bf16 = build_protocol(suite, smoke, {"sac": {"precision": "bf16"}}, None)
    assert fp32.sac.precision == "fp32"  # the default until bf16 is shown harmless
    assert fp32.config_hash() != bf16.config_hash()


def test_a_bad_precision_names_the_valid_ones() -> None:
    with pytest.raises(ExperimentError, match=r"sac.precision = 'fp16' is invalid; it must be "
                       r"one of \('fp32', 'bf16', 'auto'\)"):
        build_protocol(load_suite(), load_presets()["smoke"], {"sac": {"precision": "fp16"}},
                       None)


@pytest.mark.parametrize(("args", "message"), [
    (["--precision", "fp16"], "sac.precision = 'fp16' is invalid"),
    (["--precision", "auto", "--set", "sac.precision=fp32"],
     "--precision auto and --set sac.precision=fp32 disagree"),
])
def test_run_refuses_a_bad_precision_before_writing(tmp_path: Path, args: list[str],
                                                    message: str) -> None:
    db = tmp_path / "runs.sqlite"
    result = subprocess.run([sys.executable, "-m", "lrlbench", "run", "--algo", "sac",
                             "--preset", "smoke", "--db", str(db), *args],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert not db.exists()
