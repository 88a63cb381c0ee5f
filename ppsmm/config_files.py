"""`--config FILE` and `--preset NAME`: a command's options and `--set` overrides from a file or a named preset.

A config file (JSON, or YAML for `.yaml`/`.yml`) is a mapping whose keys are either the command's own options
(`steps`, `episodes`, `task`, ... : the flag's name with `_` for `-`) or config sections as `--set` takes them,
nested or dotted (`train: {batch_size: 32}` or `train.batch_size: 32`, `pps: {distill: {rollouts: 4}}`). Layers,
each over the one before: the command's defaults, the preset, the file, then the command line (flags and `--set`).
Every key is checked where it lands: an unknown option or section is a one-line error naming it and the close
matches, and `--set` keys go through the same strict overrides as on the command line.

    ppsmm train --config my_run.yaml --set train.lr=1e-3
    ppsmm bench --preset smoke --tasks phone --out /tmp/bench
"""
from __future__ import annotations

import difflib
import json
from pathlib import Path
from typing import Any, Mapping

from ppsmm.overrides import leaves

# Named presets per command: what a paper reproduction, the demo and a seconds-long smoke run set. The paper's
# budget is 20,000 steps of batch 64 per stage and gamma 0.4 at every step (paper App. training details); the demo's
# 1,000 steps per stage validated best on held-out layouts (results/recipe-validation) and fit a laptop CPU's
# minutes; `smoke` exercises the whole path in seconds and measures nothing.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "train": {"paper": {"steps": 20000, "train.batch_size": 64},
              "demo": {"steps": 1000},
              "smoke": {"steps": 2, "train.batch_size": 4, "train.warmup": 1}},
    "eval": {"paper": {"episodes": 100, "seed_start": 1000},
             "demo": {"episodes": 50, "seed_start": 1000},
             "smoke": {"episodes": 1, "num_envs": 1}},
    "bench": {"paper": {"steps": 20000, "demos": 50, "episodes": 100},
              "demo": {"steps": 1000, "demos": 50, "episodes": 50, "robustness": "", "budget_steps": ""},
              "smoke": {"steps": 2, "demos": 2, "episodes": 1, "num_envs": 1, "robustness": "", "budget_steps": "",
                        "latency_chunks": 1, "latency_batches": "1", "held_out_demos": 1, "alignment_frames": 1,
                        "train.batch_size": 4, "train.warmup": 1}},
    "demo": {"paper": {"steps": 20000, "episodes": 100, "gamma": 0.4, "steering_schedule": "constant", "recipe": "full"},
             "demo": {},
             "smoke": {"steps": 2, "demos": 2, "episodes": 2}},
}
CONFIGURABLE = tuple(PRESETS)
"""The commands that take `--config` and `--preset`."""


def read_config_file(path: Path) -> dict[str, Any]:
    """The mapping a JSON or YAML config file holds; a one-line ValueError for a missing, unreadable or non-mapping
    file (YAML needs PyYAML, which the full install has; the core reads JSON with the standard library)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--config {path}: expected a JSON or YAML file, got {'a folder' if path.exists() else 'none'}")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml  # only for YAML files: the core imports with torch alone

            value = yaml.safe_load(text)  # safe_load: plain data only, never objects (no code on load)
        else:
            value = json.loads(text)
    except Exception as err:  # a parser's own error, named with the file
        raise ValueError(f"--config {path}: not valid {'YAML' if path.suffix in ('.yaml', '.yml') else 'JSON'} "
                         f"({str(err).splitlines()[0]})") from None
    if not isinstance(value, Mapping):
        raise ValueError(f"--config {path}: expected a mapping of options and config sections, got "
                         f"{type(value).__name__}")
    return dict(value)


def preset(command: str, name: str) -> dict[str, Any]:
    """The preset `name` of `command`, or a ValueError naming the presets it has."""
    presets = PRESETS.get(command, {})
    if name not in presets:
        raise ValueError(f"--preset: expected one of {', '.join(presets)} for ppsmm {command}, got {name!r}")
    return dict(presets[name])


def split_layers(layers: Mapping[str, Any], options: Mapping[str, Any],
                 where: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """`(options, sets)`: the keys of `layers` that are the command's options (`options`: dest -> action) and the
    dotted `--set` keys of its config sections, which the command checks as it checks `--set`."""
    found, sets = {}, {}
    for key, value in layers.items():
        dest = key.replace("-", "_")
        if key == "set" and isinstance(value, Mapping):  # `--set` items as they are (a task's options on eval)
            sets.update(value)
        elif dest in options and not isinstance(value, Mapping):
            found[dest] = value
        elif "." in key or isinstance(value, Mapping):
            sets.update(leaves({key: value}))
        else:
            raise ValueError(f"{where}: unknown option {key!r}{_close(dest, tuple(options))}")
    return found, sets


def _close(name: str, choices: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(name, list(choices), n=3, cutoff=0.6)
    return f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
