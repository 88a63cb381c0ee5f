"""Loading the built-in components and user plugins into the registries."""
from __future__ import annotations

import importlib
import sys
import warnings

BUILTIN_PACKAGES = ("encoders", "tasks", "ppsmm.methods")


class PluginError(ImportError):
    """A `--plugin` module that could not be imported; the message names it."""


def load_builtins() -> None:
    """Import the shipped encoder and task packages so their `register` calls run.

    A package whose optional dependency is missing (e.g. mujoco on a torch-only GPU box) is skipped with a warning:
    the training/inference core must still work there.
    """
    for name in BUILTIN_PACKAGES:
        try:
            importlib.import_module(name)
        except ImportError as err:
            warnings.warn(f"built-in package {name!r} not loaded: {err}", stacklevel=2)


def load_builtin_encoders() -> None:
    """Register the shipped encoders (a checkpoint names them); cheap after the first call."""
    importlib.import_module("encoders")


def load_plugins(modules: list[str] | None) -> None:
    """Import each `--plugin` module (its `@REGISTRY.register(...)` decorators run at import)."""
    for module in modules or []:
        if module in sys.modules:
            continue
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise PluginError(f"--plugin {module!r} could not be imported: {err}") from err
