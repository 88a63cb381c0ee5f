"""External policies in the bench: checkpoints of lerobot's own policies (ACT, Diffusion, SmolVLA, ... trained by
the user with `lerobot-train` on ppsmm data, docs/lerobot.md) as rows of the comparison.

`--extra-policies NAME=lerobot:PATH` adds the row NAME on every task of the bench, `TASK:NAME=lerobot:PATH` on
TASK alone; the config holds them per task (`BenchConfig.extra_policies`: `{task: {NAME: spec}}`). Each is
evaluated once, closed loop, on the evaluation seeds every method runs, through its own pre- and post-processors
(`ppsmm.lerobot_policy`): the stage `eval/<task>/extra-<NAME>`, its episodes in `evals/<task>/extra-<NAME>.json`.
The stage's key holds the checkpoint's fingerprint (config, weights, processors and their state), so a retrained
checkpoint is evaluated again and one moved elsewhere is not. An external policy has nothing to choose (one
checkpoint, no gamma), so the validation protocol evaluates nothing of it: the same evaluation is its row in the
validated and the main tables, marked as not validated. Its training is what lerobot recorded beside the
checkpoint (`ppsmm.lerobot_policy.training_record`: the step and configuration; lerobot 0.4.4 records no wall
time, so the report says the time is unknown).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

from ppsmm.bases.lerobot_vla import SCHEME, check_folder, parse_spec
from ppsmm.bench.config import check_extra_policy
from ppsmm.bench.contrib import Stage
from ppsmm.checkpoint import read_json
from ppsmm.lerobot_policy import (POLICY_OPTIONS, LerobotPolicy, checkpoint_fingerprint, load_for_task,
                                  policy_type, training_record)
from ppsmm.policies import base_device
from ppsmm.specs import SpecError

if TYPE_CHECKING:
    from ppsmm.bench.config import BenchConfig
    from ppsmm.bench.runner import Bench

PREFIX = "extra-"
"""The evaluation label of an external policy NAME: `extra-<NAME>` (stage, episode log and result file)."""
SYNTAX = "NAME=lerobot:PATH (every task) or TASK:NAME=lerobot:PATH"
# Row fields of `summary.json`'s `methods` that an external policy has none of: no latency stage is planned for it.
NO_LATENCY = {"chunk_latency_ms": None, "base_chunk_latency_ms_same_run": None}


def stage_label(name: str) -> str:
    return f"{PREFIX}{name}"


def parse_extra_policies(value: str | Sequence[str], tasks: Sequence[str]) -> dict[str, dict[str, str]]:
    """`{task: {NAME: spec}}` from `--extra-policies` items (a comma-separated string, or a config file's list) on
    the bench's `tasks`; a relative PATH is made absolute (a stage may run in another directory, a Ray worker's).

    Raises:
        SpecError: naming the item that is malformed, names another task, repeats a NAME on a task, or is refused
            by `ppsmm.bench.config.check_extra_policy`.
    """
    out: dict[str, dict[str, str]] = {t: {} for t in tasks}
    for item in _items(value):
        key, sep, spec = item.partition("=")
        task, colon, name = key.strip().rpartition(":")
        if not sep or not name or (colon and not task):
            raise SpecError(f"expected {SYNTAX}, got {item!r}")
        for t in [task] if task else tasks:
            where = f"item {item!r}"
            if t not in out:
                raise SpecError(f"{where}: expected a task of the bench ({', '.join(tasks)}), got {t!r}")
            if name in out[t]:
                raise SpecError(f"{where}: expected one checkpoint per NAME and task, got {name!r} twice on {t!r}")
            check_extra_policy(where, name, spec.strip())
            out[t][name] = absolute(spec.strip())
    return {t: policies for t, policies in out.items() if policies}


def _items(value: str | Sequence[str]) -> list[str]:
    if isinstance(value, str):
        return [item.strip() for item in value.split(",") if item.strip()]
    if not all(isinstance(item, str) for item in value):
        raise SpecError(f"expected a list of {SYNTAX} strings, got {value!r}")
    return [item.strip() for item in value if item.strip()]


def absolute(spec: str) -> str:
    """`lerobot:PATH[?options]` with PATH absolute (`~` expanded); the options as given."""
    path, query = spec[len(SCHEME) + 1:].partition("?")[::2]
    return f"{SCHEME}:{Path(path).expanduser().absolute()}" + (f"?{query}" if query else "")


def check_folders(extra: Mapping[str, Mapping[str, str]]) -> None:
    """Every external checkpoint's folder (of `{task: {NAME: spec}}`) holds what lerobot's loaders read; else a
    FileNotFoundError naming it."""
    for task, policies in extra.items():
        for name, spec in policies.items():
            check_folder(spec, parse_spec(spec, POLICY_OPTIONS, what="policy")[0], what=f"{task}:{name}")


# ----- the bench's stages

def extra_stages(bench: Bench, task: str) -> list[Stage]:
    """One evaluation stage per external policy of `task`, in the order they were given."""
    return [(f"eval/{task}/{stage_label(name)}", lambda name=name: evaluate_extra(bench, task, name))
            for name in bench.cfg.extra_policies.get(task, {})]


def evaluate_extra(bench: Bench, task: str, name: str) -> dict:
    """The external policy `name` on the evaluation seeds, keyed on its checkpoint's fingerprint (and its options:
    a VLA's offline assets); gamma is 0, as nothing steers it."""
    spec = bench.cfg.extra_policies[task][name]
    path, options = parse_spec(spec, POLICY_OPTIONS, what="policy")
    check_folder(spec, path, what="policy")
    parts = {"external": checkpoint_fingerprint(path), **({"options": options} if options else {})}
    training = training_record(path)  # read before any episode: a damaged record fails the stage at once
    device = base_device(bench.base)  # where the bench's networks run
    make_policy = lambda: load_for_task(spec, task, dict(bench.cfg.task_overrides), device)  # noqa: E731
    return bench.episode_stage(f"eval/{task}/{stage_label(name)}", task, f"{SCHEME}:{policy_type(path)}",
                               make_policy, 0.0, parts, external=lambda policy: describe(policy, training))


def describe(policy: LerobotPolicy, training: dict[str, Any]) -> dict[str, Any]:
    """What the stage and the summary record of an external policy (`training`: `training_record`'s)."""
    return {"kind": SCHEME, "type": policy.kind, "spec": policy.spec, "fingerprint": policy.fingerprint,
            "trainable_parameters": policy.trainable_parameters(), "training": training}


# ----- summary rows

def extra_rows(cfg: BenchConfig, results: dict[str, Any], task: str) -> dict[str, dict]:
    """`summary.json`'s `methods` rows of `task`'s evaluated external policies: the fields of every row (no
    training seconds, the time being unknown; no latency) and `external`, what the stage recorded of it."""
    rows = {}
    for name in cfg.extra_policies.get(task, {}):
        ev = results.get(f"eval/{task}/{stage_label(name)}")
        if ev is None or "external" not in ev:
            continue
        row = {k: ev[k] for k in ("success_rate", "ci95", "episodes", "successes")}
        own = ev["external"]
        rows[name] = {**row, "outcomes": ev.get("outcomes"), "train_seconds": own["training"]["seconds"],
                      "trainable_parameters": own["trainable_parameters"], **NO_LATENCY, "external": own}
    return rows


def extra_episodes(bench: Bench, task: str, names: Sequence[str]) -> dict[str, list[dict]]:
    """The `per_episode` rows of the external policies `names` of `task`, by NAME (for the same-seed pairings)."""
    evals = bench.out / "evals" / task
    return {name: read_json(path)["per_episode"] for name in names
            if (path := evals / f"{stage_label(name)}.json").is_file()}
