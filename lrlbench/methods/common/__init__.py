"""What several methods share, and all a new method needs besides ``lrlbench.sac.hooks`` and
the registry: option checks (``validate``: rules, ``check_options``, ``MIB``), episodic
memories and the methods built on them (``memory``: ``EpisodicMemory``,
``EpisodicMemoryMethod``, ``ReplayMethod``), the merged quadratic penalty of L2, EWC and MAS
(``penalty``) and per-layer trunk gradients from forward taps (``trunk``: EWC's Fisher, GEM's
per-task rows). Every public name is re-exported here, so a method imports this package only.
"""

from lrlbench.methods.common.memory import (
    EpisodicMemory,
    EpisodicMemoryMethod,
    ReplayConfig,
    ReplayMethod,
    StackedObs,
)
from lrlbench.methods.common.penalty import (
    Quadratic,
    QuadraticPenalty,
    first_layer_weight,
    nbytes,
    trunk_snapshot,
)
from lrlbench.methods.common.trunk import check_taps, flat, tap_linears, trunk_linears
from lrlbench.methods.common.validate import (
    BOOL,
    FRACTION,
    MEMORY_CAP,
    MIB,
    NON_NEGATIVE,
    POSITIVE_INT,
    REFERENCE,
    Rule,
    cap_bytes,
    check_options,
    is_int,
    is_number,
    one_of,
    optional,
)

__all__ = [
    "BOOL",
    "FRACTION",
    "MEMORY_CAP",
    "MIB",
    "NON_NEGATIVE",
    "POSITIVE_INT",
    "REFERENCE",
    "EpisodicMemory",
    "EpisodicMemoryMethod",
    "Quadratic",
    "QuadraticPenalty",
    "ReplayConfig",
    "ReplayMethod",
    "Rule",
    "StackedObs",
    "cap_bytes",
    "check_options",
    "check_taps",
    "first_layer_weight",
    "flat",
    "is_int",
    "is_number",
    "nbytes",
    "one_of",
    "optional",
    "tap_linears",
    "trunk_linears",
    "trunk_snapshot",
]
