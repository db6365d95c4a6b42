"""The store's errors: each message is one line fit for the CLI to print (exit code 2)."""

from __future__ import annotations


class StoreError(Exception):
    """Base of the store's errors; each message is one line fit for the CLI to print."""


class DatabaseError(StoreError):
    """The database cannot be used: wrong file, unwritable place, or another schema version."""


class ConfigMismatchError(StoreError):
    """An experiment of that name exists with another configuration."""

    def __init__(self, name: str, keys: list[str]) -> None:
        self.name, self.keys = name, keys
        super().__init__(f"experiment {name!r} exists with a different config (differing keys: "
                         f"{', '.join(keys) or 'none at the top level'}); choose another name or "
                         f"force to replace its config (its jobs are kept)")


class UnknownExperimentError(StoreError):
    """No experiment of that name (or none at all); the message names the existing ones."""

    def __init__(self, name: str | None, existing: list[str], where: str = "the database"
                 ) -> None:
        self.name, self.existing = name, existing
        if name is None:
            super().__init__(f"no experiments in {where}; start one with lrlbench run")
        else:
            super().__init__(f"no experiment named {name!r}; existing: "
                             f"{', '.join(existing) if existing else '(none)'}")


class StoreLostError(StoreError):
    """The database an experiment runs in was deleted, replaced or became unusable under it;
    whatever is written now would be lost, so the run stops."""


class IncompleteJobError(StoreError):
    """A job asked to be marked done without all its K×K final evaluations stored."""
