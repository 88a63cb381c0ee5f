"""`--set a.b.c=value` overrides on frozen dataclass configs (openpi style: no framework magic)."""
from __future__ import annotations

import dataclasses
import json
from typing import Any, Iterator, Mapping


def parse_sets(items: list[str]) -> dict[str, Any]:
    """`["proxy.token_dim=64", "train.lr=1e-3"] -> {"proxy.token_dim": 64, "train.lr": 0.001}`; values are JSON
    where they parse, strings otherwise."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def apply(config: Any, path: str, value: Any, where: str = "") -> Any:
    """A copy of `config` with the dotted `path` set to `value`; mappings take new keys, dataclasses do not."""
    head, _, rest = path.partition(".")
    here = f"{where}.{head}" if where else head
    if dataclasses.is_dataclass(config):
        names = [f.name for f in dataclasses.fields(config)]
        if head not in names:
            raise ValueError(f"--set {here}: unknown key; expected one of {[f'{where}.{n}'.lstrip('.') for n in names]}")
        current = getattr(config, head)
        new = apply(current, rest, value, here) if rest else _coerce(value, current, here)
        return dataclasses.replace(config, **{head: new})
    if isinstance(config, Mapping):
        out = dict(config)
        out[head] = apply(out.get(head, {}), rest, value, here) if rest else value
        return out
    raise ValueError(f"--set {here}: {where or 'value'} is a {type(config).__name__}, not a config section")


def _coerce(value: Any, current: Any, where: str) -> Any:
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(current, bool) and not isinstance(value, bool):
        raise ValueError(f"--set {where}: expected true/false, got {value!r}")
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if current is not None and not isinstance(current, (dict, Mapping)) and not isinstance(value, type(current)):
        raise ValueError(f"--set {where}: expected {type(current).__name__}, got {value!r}")
    return value


def leaves(tree: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """`("a.b", v)` for every leaf of a nested mapping (an empty mapping is a leaf): the dotted `--set` paths a
    config file or a recorded config holds."""
    for key, value in tree.items():
        if isinstance(value, Mapping) and value:
            yield from leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def apply_all(sections: dict[str, Any], sets: Mapping[str, Any]) -> dict[str, Any]:
    """Apply every `section.path=value` to the named config sections (`proxy`, `train`, `task`, ...)."""
    out = dict(sections)
    for path, value in sets.items():
        head, _, rest = path.partition(".")
        if head not in out or not rest:
            raise ValueError(f"--set {path}: expected '<section>.<key>=value' with section in {sorted(out)}")
        try:
            out[head] = apply(out[head], rest, value, head)
        except ValueError as err:  # a config's own check (e.g. train.batch_size >= 1) names the key, not the option
            raise ValueError(str(err) if str(err).startswith("--set") else f"--set {err}") from err
    return out
