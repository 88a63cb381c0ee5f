"""Small, strict registries: explicit names, duplicates raise, misses suggest close matches."""
from __future__ import annotations

import contextlib
import difflib
import fnmatch
from typing import Any, Callable, Iterator, TypeVar

T = TypeVar("T")


class RegistryError(KeyError):
    """An unknown or duplicate registry name. `str()` is a one-line, user-facing message."""

    def __str__(self) -> str:  # KeyError would wrap the message in quotes
        return str(self.args[0]) if self.args else ""


class Registry:
    """A named map from strings to components (classes or factories).

    >>> ENCODERS = Registry("encoder")
    >>> @ENCODERS.register("mlp")
    ... class MLP: ...
    >>> ENCODERS.get("mlp") is MLP
    True
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Any] = {}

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
        if name not in self._entries:
            close = difflib.get_close_matches(name, list(self._entries), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            known = ", ".join(sorted(self._entries)) or "none registered"
            raise RegistryError(f"unknown {self.kind} {name!r}{hint} (known: {known})")
        return self._entries[name]

    def names(self, pattern: str = "*") -> list[str]:
        """Sorted names matching a shell-style wildcard pattern."""
        return sorted(n for n in self._entries if fnmatch.fnmatchcase(n, pattern))

    @contextlib.contextmanager
    def temporary(self, name: str, obj: Any) -> Iterator[Any]:
        """Register `obj` for the duration of a `with` block (tests), then remove it again."""
        self.register(name)(obj)
        try:
            yield obj
        finally:
            self._entries.pop(name, None)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"


ENCODERS = Registry("encoder")
TASKS = Registry("task")
METHODS = Registry("method")
BASES = Registry("base")
