"""The bench's stages in order: `[(name, run)]`, each `run()` one of `Bench`'s stage methods or a study of
`ppsmm.bench.studies`. The order makes a partial run most useful: what needs no baseline training (the base, PPS,
its reference-free ablation, the gamma sweep, their robustness) comes before the baselines, and the budget axis and
the grasp studies come last. The names are the ledger's (`stages/*.json`) and `--only`'s, so a change here renames
recorded stages: keep them stable."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

from ppsmm.bench import studies
from ppsmm.bench.config import FLOP_METHODS, UPPER_BOUND_ROWS, budget_label, needs_training, run_owner, \
    velocity_field_owner
from ppsmm.registry import METHODS

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench

Stage = tuple[str, Callable[[], Any]]


def bench_plan(bench: Bench) -> list[Stage]:
    """Every stage of `bench`'s configuration, in run order."""
    cfg, tasks = bench.cfg, bench.cfg.tasks
    stages: list[Stage] = []
    add = lambda name, fn: stages.append((name, fn))  # noqa: E731

    for t in tasks:
        add(f"data/{t}", lambda t=t: bench.data(t))
    first = [m for m in ("base", "pps", "pps-no-ref") if m in cfg.methods or m in cfg.robustness]
    for m in first:
        _method_stages(bench, m, stages)
    if "pps" in cfg.methods:
        for t in tasks:
            for g in cfg.gammas:
                if g not in (0.0, cfg.gamma):  # 0 is the base bit for bit; cfg.gamma is the main row
                    add(f"eval/{t}/pps-g{g:g}", lambda t=t, g=g: bench.evaluate(t, "pps", g, label=f"pps-g{g:g}"))
        for t in tasks:
            for d in METHODS.get("pps").diagnostics:
                add(f"eval/{t}/{d}", lambda t=t, d=d: bench.evaluate(t, d))
        for t in tasks:
            add(f"alignment/{t}", lambda t=t: studies.alignment(bench, t))
    _robustness_stages(bench, [m for m in cfg.robustness if m in first], stages)
    rest = [m for m in cfg.methods_to_train() if m not in first]
    for m in rest[:2]:  # the two strongest baselines in the paper (Specialist, LoRA-MM) before the analysis
        _method_stages(bench, m, stages)
    if "pps" in cfg.methods:
        tuned = velocity_field_owner("tuned")
        for t in tasks:
            add(f"train/{t}/{tuned}", lambda t=t: bench.train(t, tuned))
            add(f"alignment/{t}/tuned", lambda t=t: studies.alignment(bench, t, tuned=True))
    for m in rest[2:]:
        _method_stages(bench, m, stages)
    _robustness_stages(bench, [m for m in cfg.robustness if m not in first], stages)
    if "pps" in cfg.methods_to_train():  # the upper bound of steering and the first-chunk picks
        for t in tasks:
            for row in UPPER_BOUND_ROWS:
                add(f"upper-bound/{t}/{row}", lambda t=t, row=row: studies.upper_bound(bench, t, row))
            add(f"first-chunk/{t}", lambda t=t: studies.first_chunk(bench, t))
    if any(m in cfg.methods_to_train() for m in FLOP_METHODS):
        for t in tasks:
            add(f"cost/{t}", lambda t=t: studies.cost(bench, t))
    _budget_stages(bench, stages)
    _grasp_stages(bench, stages)
    return stages


def _method_stages(bench: Bench, method: str, stages: list[Stage]) -> None:
    """`method`'s training (if it owns a run), main evaluation and latency on every task."""
    for t in bench.cfg.tasks:
        if run_owner(method) == method and needs_training(method):
            stages.append((f"train/{t}/{method}", lambda t=t: bench.train(t, method)))
        if method in bench.cfg.methods:
            stages.append((f"eval/{t}/{method}", lambda t=t: bench.evaluate(t, method)))
            if needs_training(method):
                stages.append((f"latency/{t}/{method}", lambda t=t: studies.latency(bench, t, method)))


def _robustness_stages(bench: Bench, methods: list[str], stages: list[Stage]) -> None:
    for t in bench.cfg.tasks:
        for m in methods:
            stages.append((f"eval/{t}/{m}-perturbed", lambda t=t, m=m: bench.robustness(t, m)))


def _budget_stages(bench: Bench, stages: list[Stage]) -> None:
    """Each budget label at each budget step (the final step's stage is the main evaluation, added here only if
    the main plan lacks it)."""
    cfg, planned = bench.cfg, {name for name, _ in stages}
    for t in cfg.tasks:
        for m in cfg.budget_labels():
            for s in cfg.budget_points():
                name = f"eval/{t}/{m}" if s >= cfg.train.steps else f"eval/{t}/{budget_label(m, s)}"
                if name not in planned:
                    stages.append((name, lambda t=t, m=m, s=s: bench.budget(t, m, s)))
                    planned.add(name)


def _grasp_stages(bench: Bench, stages: list[Stage]) -> None:
    """The grasp study of the base and of every budget-axis row (the same episodes as their evaluations), so how
    failures change with training steps is told apart by grasp stage."""
    cfg = bench.cfg
    for t in cfg.tasks:
        stages.append((f"grasps/{t}/base", lambda t=t: studies.grasps(bench, t, "base")))
        for m in cfg.budget_labels():
            for s in cfg.budget_points():
                row = m if s >= cfg.train.steps else budget_label(m, s)
                stages.append((f"grasps/{t}/{row}", lambda t=t, m=m, s=s: studies.grasps(bench, t, m, s)))
