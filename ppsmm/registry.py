"""Small, strict registries: explicit names, duplicates raise, misses suggest close matches."""
from __future__ import annotations

import contextlib
import difflib
import fnmatch
import importlib
import warnings
from typing import Any, Callable, Iterator, TypeVar

T = TypeVar("T")


class RegistryError(KeyError):
    """An unknown or duplicate registry name. `str()` is a one-line, user-facing message."""

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0]) if self.args else ""


class Registry:
    """A named map from strings to components (classes or factories).

    `builtins` names the packages whose import registers the shipped entries; they are imported on the first
    lookup (`get`, `names`, `in`, `len`), so a fresh interpreter lists them without importing them by hand. A
    built-in package whose optional dependency is missing (e.g. mujoco for `tasks`) is skipped with a warning.

    >>> ENCODERS = Registry("encoder")
    >>> @ENCODERS.register("mlp")
    ... class MLP: ...
    >>> ENCODERS.get("mlp") is MLP
    True
    """

    def __init__(self, kind: str, builtins: tuple[str, ...] = ()):
        self.kind, self.builtins = kind, builtins
        self._entries: dict[str, Any] = {}
        self._builtins_loaded = not builtins

    def load_builtins(self) -> None:
        """Import the built-in packages once (cheap afterwards)."""
        if self._builtins_loaded:
            return
        self._builtins_loaded = True  # first: the import itself registers here and may look entries up
        for module in self.builtins:
            try:
                importlib.import_module(module)
            except ImportError as err:
                warnings.warn(f"built-in {self.kind}s of {module!r} not loaded: {err}", stacklevel=3)

    def register(self, name: str) -> Callable[[T], T]:
        """Decorator registering `obj` under `name`; a name already taken raises."""
        if not isinstance(name, str) or not name:
            raise RegistryError(f"{self.kind} name must be a non-empty string, got {name!r}")

        def deco(obj: T) -> T:
            if name in self._entries:
                raise RegistryError(f"{self.kind} {name!r} is already registered ({self._entries[name]!r})")
            self._entries[name] = obj
            return obj

        return deco

    def get(self, name: str) -> Any:
        """The entry for `name`; an unknown name raises with the close matches."""
        self.load_builtins()
        if name not in self._entries:
            close = difflib.get_close_matches(name, list(self._entries), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            known = ", ".join(sorted(self._entries)) or "none registered"
            raise RegistryError(f"unknown {self.kind} {name!r}{hint} (known: {known})")
        return self._entries[name]

    def names(self, pattern: str = "*") -> list[str]:
        """Sorted names matching a shell-style wildcard pattern."""
        self.load_builtins()
        return sorted(n for n in self._entries if fnmatch.fnmatchcase(n, pattern))

    def items(self) -> list[tuple[str, Any]]:
        """`(name, entry)` in registration order (where order matters, e.g. the bench's studies)."""
        self.load_builtins()
        return list(self._entries.items())

    @contextlib.contextmanager
    def temporary(self, name: str, obj: Any) -> Iterator[Any]:
        """Register `obj` for the duration of a `with` block (tests), then remove it again."""
        self.register(name)(obj)
        try:
            yield obj
        finally:
            self._entries.pop(name, None)

    def __contains__(self, name: object) -> bool:
        self.load_builtins()
        return name in self._entries

    def __len__(self) -> int:
        self.load_builtins()
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"


ENCODERS = Registry("encoder", builtins=("encoders",))
TASKS = Registry("task", builtins=("tasks",))
METHODS = Registry("method", builtins=("ppsmm.methods",))
BASES = Registry("base", builtins=("ppsmm.bases",))
STUDIES = Registry("study", builtins=("ppsmm.studies",))
# Named, ordered task lists a base is pretrained on (`ppsmm pretrain-base --suite`): the order matters, a task's
# place in it sets its collection seeds.
SUITES = Registry("suite", builtins=("tasks",))
