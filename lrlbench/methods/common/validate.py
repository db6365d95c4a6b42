"""Checks of method options, run in each config's ``__post_init__``.

Options arrive from the command line (``--set``, parsed as TOML) and from stored JSON, so a
value's type is checked as well as its range, and a bool is never a number (``True`` would
otherwise pass as 1 for a coefficient).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

MIB = 2**20
"""Bytes per MiB: the unit of every ``memory_cap_mb``."""


def is_number(value: object) -> bool:
    """An int or a float, but not a bool."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def is_int(value: object) -> bool:
    """An int, but not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class Rule:
    """What a valid option value is: a predicate and its description for the error."""

    ok: Callable[[Any], bool]
    valid: str
    """Completes "it must be ...", e.g. "a positive int"."""


POSITIVE_INT = Rule(lambda v: is_int(v) and v > 0, "a positive int")
NON_NEGATIVE = Rule(lambda v: is_number(v) and v >= 0, ">= 0")
FRACTION = Rule(lambda v: is_number(v) and 0 <= v <= 1, "in [0, 1]")
BOOL = Rule(lambda v: isinstance(v, bool), "a bool")
MEMORY_CAP = Rule(lambda v: v is None or (is_number(v) and v > 0), "> 0 or None")
"""A ``memory_cap_mb``: None (no cap) or a positive number of MiB."""
REFERENCE = Rule(lambda v: v in ("memory", "buffer"), 'one of "memory", "buffer"')
"""Where GEM's and A-GEM's past-task rows come from: the episodic memories (the papers) or
fresh rows of the full past replay buffers every update (the paper authors' code)."""


def one_of(*values: str) -> Rule:
    """A string among ``values`` (a method's named variants)."""
    return Rule(lambda v: isinstance(v, str) and v in values,
                "one of " + ", ".join(f'"{v}"' for v in values))


def optional(rule: Rule) -> Rule:
    """``rule``, or None."""
    return Rule(lambda v: v is None or rule.ok(v), f"{rule.valid} or None")


def check_options(config: object, **rules: Rule) -> None:
    """Raise a ValueError naming the first option of ``config`` that breaks its rule."""
    for name, rule in rules.items():
        value = getattr(config, name)
        if not rule.ok(value):
            raise ValueError(f"{type(config).__name__}.{name} = {value!r} is invalid; "
                             f"it must be {rule.valid}")


def cap_bytes(cap_mb: float | None) -> int | None:
    """A ``memory_cap_mb`` in bytes (None: no cap)."""
    return None if cap_mb is None else int(cap_mb * MIB)
