"""Which code, libraries, machine and precision computed something, and how to tell mixtures.

An experiment records its `Provenance` once, when it is created. Every attempt of a job records
an `AttemptProvenance` when it is claimed (schema 3), because jobs may run days later, after
the code changed, on another machine or with another torch: a stored number can then say what
computed it, and a report can say when it aggregates numbers of several origins.
"""

from __future__ import annotations

import functools
import platform
import socket
import subprocess
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from importlib import metadata
from pathlib import Path

import lrlbench

_VERSIONED_PACKAGES = ("lrlbench", "torch", "numpy", "mujoco", "dm-control", "sqlalchemy")
UNKNOWN = "unknown"


@dataclass(frozen=True)
class Provenance:
    """Where an experiment was created: code revision, package versions, host."""

    git_sha: str | None
    dirty: bool
    versions: dict[str, str]
    host: str

    @classmethod
    def collect(cls) -> Provenance:
        """The running lrlbench's; git fields only when lrlbench is imported from its checkout."""
        sha, dirty = _git_state()
        versions = {"python": platform.python_version()}
        for package in _VERSIONED_PACKAGES:
            version = _version(package)
            if version is not None:
                versions[package] = version
        return cls(sha, dirty, versions, socket.gethostname())


@dataclass(frozen=True, kw_only=True)
class AttemptProvenance:
    """What computed one attempt of a job. Every field None: recorded before schema 3
    ("unknown"); `dm_control_version` alone None: before schema 5; `git_sha` alone None:
    lrlbench was not imported from a git checkout."""

    lrlbench_version: str | None = None
    git_sha: str | None = None
    dirty: bool | None = None
    torch_version: str | None = None
    mujoco_version: str | None = None
    numpy_version: str | None = None
    dm_control_version: str | None = None  # schema 5
    host: str | None = None
    cpu: str | None = None
    device: str | None = None
    precision: str | None = None

    @classmethod
    def collect(cls, *, device: str | None = None, precision: str | None = None
                ) -> AttemptProvenance:
        """This process's facts (code and machine are looked up once per process: the code a
        process runs is the code it imported), with the device and precision given."""
        return replace(_this_process(), device=device, precision=precision)

    @property
    def known(self) -> bool:
        return self.lrlbench_version is not None

    @property
    def revision(self) -> str:
        """Short sha with `+dirty`; the lrlbench version outside a checkout; 'unknown'."""
        if not self.known:
            return UNKNOWN
        if self.git_sha is None:
            return f"lrlbench {self.lrlbench_version} (no git)"
        return self.git_sha[:8] + ("+dirty" if self.dirty else "")

    @property
    def libraries(self) -> str:
        if not self.known:
            return UNKNOWN
        return (f"torch {self.torch_version or '-'}, mujoco {self.mujoco_version or '-'}, "
                f"dm-control {self.dm_control_version or '-'}, numpy {self.numpy_version or '-'}")


# What a report compares across the jobs it aggregates; each facet counted in jobs.
FACETS: dict[str, Callable[[AttemptProvenance], str]] = {
    "code revisions": lambda p: p.revision,
    "library versions": lambda p: p.libraries,
    "machines": lambda p: p.host or UNKNOWN,
    "CPU models": lambda p: p.cpu or UNKNOWN,
    "devices": lambda p: p.device or UNKNOWN,
    "precisions": lambda p: p.precision or UNKNOWN,
}


def counted(values: Iterable[str]) -> str:
    """'a (3 jobs), b (1 job)', most frequent first."""
    return ", ".join(f"{value} ({n} job{'s' if n != 1 else ''})"
                     for value, n in Counter(values).most_common())


def mixture_note(provenances: Iterable[AttemptProvenance]) -> str | None:
    """One line naming every facet on which these jobs differ, and dirty trees, with job
    counts; None when they agree (all unknown counts as agreeing: nothing to compare)."""
    provs = list(provenances)
    parts = []
    for facet, key in FACETS.items():
        values = [key(p) for p in provs]
        if len(set(values)) > 1:
            parts.append(f"{len(set(values))} {facet}: {counted(values)}")
    dirty = [p.revision for p in provs if p.dirty]
    if dirty and len({p.revision for p in provs}) == 1:
        parts.append(f"a dirty tree: {counted(dirty)}")
    return f"jobs computed by {'; '.join(parts)}" if parts else None


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


@functools.cache
def _this_process() -> AttemptProvenance:
    sha, dirty = _git_state()
    return AttemptProvenance(
        lrlbench_version=lrlbench.__version__, git_sha=sha, dirty=dirty,
        torch_version=_version("torch"), mujoco_version=_version("mujoco"),
        numpy_version=_version("numpy"), dm_control_version=_version("dm-control"),
        host=socket.gethostname(), cpu=cpu_model())


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git_state() -> tuple[str | None, bool]:
    """(HEAD, dirty) of the checkout lrlbench is imported from; (None, False) otherwise."""
    root = Path(lrlbench.__file__).resolve().parent.parent
    top = _git(root, "rev-parse", "--show-toplevel")
    in_checkout = top is not None and Path(top).resolve() == root
    sha = _git(root, "rev-parse", "HEAD") if in_checkout else None
    return sha, bool(in_checkout and _git(root, "status", "--porcelain"))


def _git(cwd: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()
