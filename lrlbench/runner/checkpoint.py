"""Checkpoints of a running job that say whose they are, and prove they are whole.

A file is a magic line, one JSON header line (format, the identity of the job it belongs to,
the attempt that wrote it, the payload's length and SHA-256) and the payload (`torch.save` of
the state). Loading checks all of it before unpickling anything, then unpickles with
`torch.load(weights_only=True)`, so a checkpoint can neither run code nor be taken for
another job's (another seed's, another experiment's, another database's).

Written to a temporary file in the same folder, fsynced, then renamed over the old one, so a
crash leaves either the previous checkpoint or the new one, never half of one; a failed write
(a full disk) removes its temporary file.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

FORMAT = 2
MAGIC = b"lrlbench checkpoint\n"
MAX_HEADER = 64 * 1024


class CheckpointError(RuntimeError):
    """A checkpoint file that is unreadable, truncated, altered or of another format."""


class ForeignCheckpointError(CheckpointError):
    """A whole checkpoint that belongs to another job (or database, experiment, protocol)."""


@dataclass(frozen=True)
class Identity:
    """What a checkpoint belongs to: a job of an experiment of a results database."""

    database: str
    """The database's own identifier (its `meta` row), not its path or URL."""
    experiment: str
    job_id: int
    protocol_hash: str
    method: str
    order: tuple[str, ...]
    seed: int

    def describe(self) -> str:
        return (f"job {self.job_id} ({self.method}, order {','.join(self.order)}, seed "
                f"{self.seed}) of experiment {self.experiment!r} in database {self.database}")


def save(path: Path, state: dict[str, Any], identity: Identity, attempt: int) -> None:
    """Write `state` for `identity`, as written by `attempt`, atomically."""
    payload = io.BytesIO()
    torch.save(state, payload)
    data = payload.getvalue()
    header = {"format": FORMAT, "identity": asdict(identity), "attempt": attempt,
              "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tmp.open("wb") as f:
            f.write(MAGIC + json.dumps(header).encode() + b"\n")
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"cannot write checkpoint {path}: {e.strerror or e}") from None
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load(path: Path, identity: Identity | None = None, attempt: int | None = None
         ) -> dict[str, Any]:
    """The state saved at `path`, after checking that it is whole and, when given, that it
    belongs to `identity` and was written by an attempt before `attempt`."""
    header, data = _read(path)
    if identity is not None:
        theirs = _identity(path, header)
        if theirs != identity:
            raise ForeignCheckpointError(f"checkpoint {path} belongs to {theirs.describe()}, "
                                         f"not to {identity.describe()}")
    if attempt is not None and not (isinstance(header.get("attempt"), int)
                                    and header["attempt"] < attempt):
        raise ForeignCheckpointError(f"checkpoint {path} was written by attempt "
                                     f"{header.get('attempt')!r}, not by one before {attempt}")
    try:
        state = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    except Exception as e:  # torch raises many types for a damaged payload
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(e).__name__}); delete "
                              "it to restart that job from scratch") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds no lrlbench state")
    return state


def _read(path: Path) -> tuple[dict[str, Any], bytes]:
    try:
        with path.open("rb") as f:
            magic = f.read(len(MAGIC))
            line = f.readline(MAX_HEADER)
            data = f.read()
    except OSError as e:
        raise CheckpointError(f"checkpoint {path} cannot be read ({e.strerror})") from None
    if magic != MAGIC:
        raise CheckpointError(f"checkpoint {path} is not an lrlbench checkpoint of format "
                              f"{FORMAT} (corrupted, or written by an older lrlbench); delete "
                              "it to restart that job from scratch")
    try:
        header = json.loads(line)
    except ValueError:
        header = None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} has a damaged header; delete it to restart "
                              "that job from scratch")
    if header.get("bytes") != len(data) or header.get("sha256") != hashlib.sha256(
            data).hexdigest():
        raise CheckpointError(f"checkpoint {path} is truncated or altered (its checksum does "
                              "not match); delete it to restart that job from scratch")
    return header, data


def _identity(path: Path, header: dict[str, Any]) -> Identity:
    raw = header.get("identity")
    try:
        return Identity(**{**raw, "order": tuple(raw["order"])})  # type: ignore[arg-type]
    except (TypeError, KeyError):
        raise CheckpointError(f"checkpoint {path} does not say whose it is") from None
