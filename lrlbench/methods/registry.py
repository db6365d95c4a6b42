"""Name → method class and config dataclass. A new method is one file in this package that
decorates its class with `@register(...)`; `available()` imports every module here."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lrlbench.sac.hooks import Method

CATEGORIES = ("baseline", "regularisation", "gradient", "memory", "expansion")


class UnknownMethodError(ValueError):
    """A method name or option that is not registered."""


@dataclass(frozen=True)
class MethodInfo:
    name: str
    cls: type[Method]
    config_cls: type
    category: str

    def config(self, overrides: dict[str, Any] | None = None) -> Any:
        """The method's config: its defaults with `overrides` applied and validated (the
        config dataclass checks its own values), without building the method."""
        fields = {f.name: f for f in dataclasses.fields(self.config_cls)}
        for key in overrides or {}:
            if key not in fields:
                valid = ", ".join(fields) or "none"
                raise UnknownMethodError(
                    f"method {self.name!r} has no option {key!r}; valid: {valid}"
                )
        return self.config_cls(**(overrides or {}))

    def build(self, overrides: dict[str, Any] | None = None) -> Method:
        """An instance built from `config(overrides)`."""
        return self.cls(self.config(overrides))


_REGISTRY: dict[str, MethodInfo] = {}


def register(name: str, config: type, category: str) -> Callable[[type[Method]], type[Method]]:
    """Class decorator: make a method available under `name` (the CLI's `--algo`)."""
    if category not in CATEGORIES:
        raise ValueError(f"category {category!r} is not one of {CATEGORIES}")

    def decorate(cls: type[Method]) -> type[Method]:
        if name in _REGISTRY and _REGISTRY[name].cls is not cls:
            raise ValueError(f"method name {name!r} is registered twice")
        _REGISTRY[name] = MethodInfo(name, cls, config, category)
        cls.name = name
        return cls

    return decorate


def _discover() -> None:
    import lrlbench.methods as package

    for module in pkgutil.iter_modules(package.__path__):
        # Method modules only: not this one, nor subpackages (``common``).
        if not module.ispkg and module.name != "registry":
            importlib.import_module(f"{package.__name__}.{module.name}")


def available() -> dict[str, MethodInfo]:
    """Every registered method, by name: `--algo all`'s job ids and the reports' order must
    not depend on which method module some caller happened to import first."""
    _discover()
    return dict(sorted(_REGISTRY.items()))


def get(name: str) -> MethodInfo:
    methods = available()
    if name not in methods:
        raise UnknownMethodError(f"unknown method {name!r}; valid: {', '.join(methods)}")
    return methods[name]
