"""The validation protocol: what a user would choose on held-out layouts, chosen by one rule for every method.

Every trained method of the main table is evaluated on `cfg.validation_episodes` validation layouts (seeds from
`cfg.validation_seed_start`, disjoint from the demos, the evaluation seeds and the held-out alignment episodes) at
each training step it keeps a snapshot of (the budget axis's steps and the last) and, for a method that steers, at
each gamma > 0 of the sweep (gamma 0 is the base, a row of its own). The candidate with the most validation
successes is kept (ties: fewer steps, then the smaller gamma: the cheaper choice, and the one nearer the base), and
only that choice is evaluated on the evaluation seeds, as `eval/<task>/<method>-validated`. Nothing is chosen on the
evaluation seeds. An external policy (`ppsmm.bench.extra_policies`: one lerobot checkpoint) has nothing to choose:
its one evaluation on the evaluation seeds is its row here too, marked as not validated.

Stage names: `validate/<task>/<method>@<step>` and `validate/<task>/<method>-g<gamma>@<step>` (their episode logs
under `evals/<task>/validate/`), then `eval/<task>/<method>-validated`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ppsmm.bench.config import needs_training
from ppsmm.bench.contrib import Stage
from ppsmm.bench.extra_policies import stage_label
from ppsmm.registry import METHODS

if TYPE_CHECKING:
    from ppsmm.bench.config import BenchConfig
    from ppsmm.bench.runner import Bench

SUFFIX = "-validated"
"""The evaluation label of a method's validated choice: `<method>-validated`."""

Candidate = tuple[int, float | None]
"""`(training step, gamma or None for a method that does not steer)`."""


def validated_methods(cfg: BenchConfig) -> list[str]:
    """The main table's trained methods (diagnostics and the base have nothing to choose), none with validation off."""
    return chosen_for(cfg.methods, cfg.validation_episodes)


def chosen_for(methods, validation_episodes: int) -> list[str]:
    """`validated_methods` from the settings alone (a summary's `config` has them as plain values)."""
    if not validation_episodes:
        return []
    return [m for m in methods if m in METHODS and needs_training(m)]


def candidates(cfg: BenchConfig, method: str) -> list[Candidate]:
    """`method`'s candidates in the order ties are broken (fewer steps first, then the smaller gamma)."""
    spec = METHODS.get(method)
    steps = sorted({*cfg.budget_points(), cfg.train.steps}) if spec.loads_snapshots else [cfg.train.steps]
    gammas: list[float | None] = [None]
    if spec.uses_steering_strength:
        gammas = sorted({g for g in cfg.gammas if g > 0}) or [cfg.gamma]
    return [(s, g) for s in steps for g in gammas]


def label(method: str, candidate: Candidate) -> str:
    step, gamma = candidate
    return f"{method}@{step}" if gamma is None else f"{method}-g{gamma:g}@{step}"


def validation_stages(bench: Bench, task: str, method: str | None = None) -> list[Stage]:
    """Every validated method's (or `method`'s alone: none if it is not validated) candidates on the validation
    seeds, each method's followed by its validated evaluation."""
    stages: list[Stage] = []
    for m in validated_methods(bench.cfg):
        if method is not None and m != method:
            continue
        for c in candidates(bench.cfg, m):
            stages.append((f"validate/{task}/{label(m, c)}", lambda m=m, c=c: _validate(bench, task, m, c)))
        stages.append((f"eval/{task}/{m}{SUFFIX}", lambda m=m: evaluate_choice(bench, task, m)))
    return stages


def _validate(bench: Bench, task: str, method: str, candidate: Candidate) -> dict:
    step, gamma = candidate
    cfg = bench.cfg
    return bench.evaluate(task, method, gamma=cfg.gamma if gamma is None else gamma, label=label(method, candidate),
                          checkpoint=None if step >= cfg.train.steps else step, kind="validate",
                          seeds=(cfg.validation_seed_start, cfg.validation_episodes))


def choose(results: dict[Candidate, dict]) -> Candidate:
    """The candidate with the most successes; ties go to the earliest in `candidates` order (fewer steps, then the
    smaller gamma). `results`: `{candidate: its validation result}` in that order."""
    order = {c: i for i, c in enumerate(results)}
    return max(results, key=lambda c: (results[c]["successes"], -order[c]))


def evaluate_choice(bench: Bench, task: str, method: str) -> dict:
    """`method`'s validated choice on the evaluation seeds; its validation results are recorded with it (and keyed:
    a changed validation result evaluates the new choice)."""
    cfg = bench.cfg
    results = {c: _validate(bench, task, method, c) for c in candidates(cfg, method)}  # recorded: read back
    step, gamma = chosen = choose(results)
    extra: dict[str, Any] = {"validated": {
        "steps": step, "gamma": gamma, "validation_success_rate": results[chosen]["success_rate"],
        "validation_seed_start": cfg.validation_seed_start, "validation_episodes": cfg.validation_episodes,
        # in tie-break order (a list: records are written with sorted keys)
        "candidates": [[label(method, c), r["successes"]] for c, r in results.items()]}}
    return bench.evaluate(task, method, gamma=cfg.gamma if gamma is None else gamma, label=f"{method}{SUFFIX}",
                          checkpoint=None if step >= cfg.train.steps else step, extra=extra)


def validated_block(bench: Bench, results: dict[str, dict], task: str, rows: dict[str, list[dict]]) -> dict | None:
    """The summary's `validated` block of `task`: each validated method's choice and its evaluation-seed result
    (`episode_successes`: 0/1 in seed order, from which the paired tests are computed), the base's and the external
    policies' own evaluations beside them; None with validation off."""
    cfg = bench.cfg
    methods = validated_methods(cfg)
    if not methods:
        return None
    out: dict[str, Any] = {}
    base = results.get(f"eval/{task}/base")
    if base is not None and "base" in rows:
        out["base"] = _row(base, rows["base"], None)
    for m in methods:
        r = results.get(f"eval/{task}/{m}{SUFFIX}")
        if r is not None and f"{m}{SUFFIX}" in rows:
            out[m] = _row(r, rows[f"{m}{SUFFIX}"], r["validated"])
    out.update(_external_rows(cfg, results, task, rows))
    return {"validation_seed_start": cfg.validation_seed_start, "validation_episodes": cfg.validation_episodes,
            "methods": out}


def _external_rows(cfg: BenchConfig, results: dict[str, dict], task: str, rows: dict[str, list[dict]]) -> dict:
    """The external policies' rows (`ppsmm.bench.extra_policies`): one checkpoint each, nothing to choose, so their
    one evaluation on the evaluation seeds, marked `external` (not validated); `steps`: the checkpoint's lerobot
    training step (None where lerobot recorded none)."""
    out = {}
    for name in cfg.extra_policies.get(task, {}):
        r = results.get(f"eval/{task}/{stage_label(name)}")
        if r is not None and "external" in r and name in rows:
            out[name] = {**_row(r, rows[name], None), "steps": r["external"]["training"]["step"], "external": True}
    return out


def _row(result: dict, episodes: list[dict], chosen: dict | None) -> dict:
    return {"success_rate": result["success_rate"], "ci95": result["ci95"], "episodes": result["episodes"],
            "steps": None if chosen is None else chosen["steps"], "gamma": None if chosen is None else chosen["gamma"],
            "validation_success_rate": None if chosen is None else chosen["validation_success_rate"],
            "episode_successes": [int(bool(e["success"])) for e in sorted(episodes, key=lambda e: e["seed"])]}
