"""Loading the built-in components and user plugins into the registries.

A plugin is a module whose import registers encoders, tasks or methods: named with `--plugin MODULE`, or declared
by an installed package in the entry-point group `ppsmm.plugins` (`name = "package.module"`). The modules loaded
are remembered, so a run records the plugins it was trained with and loading the run imports them again.
"""
from __future__ import annotations

import importlib
import sys
from importlib import metadata

from ppsmm.registry import BASES, ENCODERS, METHODS, SUITES, TASKS

ENTRY_POINT_GROUP = "ppsmm.plugins"

_loaded: list[str] = []  # plugin modules imported in this process, in order


class PluginError(ImportError):
    """A plugin module that could not be imported; the message names it (the cause is chained)."""


def load_builtins() -> None:
    """Import every registry's shipped packages now (encoders, tasks, methods, bases), so a plugin loaded after them
    that takes a built-in name fails at once; the registries would otherwise import them on first lookup.

    A package whose optional dependency is missing (e.g. mujoco on a torch-only GPU box) is skipped with a warning:
    the training/inference core must still work there.
    """
    for registry in (ENCODERS, TASKS, SUITES, METHODS, BASES):
        registry.load_builtins()


def load_builtin_encoders() -> None:
    """Register the shipped encoders (a checkpoint names them); cheap after the first call."""
    ENCODERS.load_builtins()


def loaded_plugins() -> list[str]:
    """The plugin modules imported so far (through `--plugin`, entry points or a loaded run)."""
    return list(_loaded)


def load_plugins(modules: list[str] | None, needed_by: str = "--plugin") -> None:
    """Import each plugin module (its `@REGISTRY.register(...)` decorators run at import).

    Any failure, an exception of any kind or `sys.exit` in the module, is a PluginError naming the module and
    `needed_by` (who asked for it: `--plugin`, a run, an entry point).
    """
    for module in modules or []:
        if module not in sys.modules:
            _import(module, needed_by)
        if module not in _loaded:
            _loaded.append(module)


def _import(module: str, needed_by: str) -> None:
    who = f"--plugin {module!r}" if needed_by == "--plugin" else f"plugin {module!r} (needed by {needed_by})"
    try:
        importlib.import_module(module)
    except SystemExit as err:
        raise PluginError(f"{who} called sys.exit({err.code!r}) while being imported") from err
    except ModuleNotFoundError as err:
        if err.name is not None and (module == err.name or module.startswith(err.name + ".")):
            raise PluginError(f"{who}: no module named {err.name!r} (is it installed or on PYTHONPATH?)") from err
        raise PluginError(f"{who} could not be imported: {err}") from err
    except Exception as err:  # a plugin is user code: whatever it raises is reported as that plugin's failure
        raise PluginError(f"{who} failed while being imported: {type(err).__name__}: {err}") from err


def entry_point_modules() -> list[tuple[str, str]]:
    """`(entry point name, module)` of every installed `ppsmm.plugins` entry point, sorted by name."""
    return sorted((ep.name, ep.module) for ep in metadata.entry_points(group=ENTRY_POINT_GROUP))


def load_entry_points() -> None:
    """Import the plugin module of every installed `ppsmm.plugins` entry point."""
    for name, module in entry_point_modules():
        load_plugins([module], needed_by=f"entry point {name!r} of group {ENTRY_POINT_GROUP!r}")
