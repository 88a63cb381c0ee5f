"""The bench's stages in order: `[(name, run)]`, a plan over TASKS x METHODS. For every method of the main table
(in `cfg.methods` order, and the owners of the robustness rows): its training, main evaluation and latency on every
task, then the studies it registered for right after (`ppsmm.bench.contrib`, phase `main`), then its validation
protocol (`ppsmm.bench.validation`: its candidates on the validation seeds and its validated evaluation); then the
external policies' evaluations (`ppsmm.bench.extra_policies`), the robustness evaluations, the methods' `late`
studies, the training cost, the budget axis and the grasp studies. The names
are the ledger's (`stages/*.json`) and `--only`'s, so a change here renames recorded stages: keep them stable."""
from __future__ import annotations

from typing import TYPE_CHECKING

from ppsmm.bench import studies
from ppsmm.bench.config import budget_label, flop_methods, needs_training, run_owner
from ppsmm.bench.contrib import Stage, studies_of
from ppsmm.bench.extra_policies import extra_stages
from ppsmm.bench.validation import validation_stages

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench


def bench_plan(bench: Bench) -> list[Stage]:
    """Every stage of `bench`'s configuration, in run order."""
    cfg, tasks = bench.cfg, bench.cfg.tasks
    stages: list[Stage] = [(f"data/{t}", lambda t=t: bench.data(t)) for t in tasks]
    # Runs a row needs but the main table does not list (PPS's for pps-no-ref alone, a robustness row's) train first.
    owners = [run_owner(m) for m in (*cfg.methods, *cfg.robustness) if needs_training(m)]
    for m in dict.fromkeys([*(o for o in owners if o not in cfg.methods), *cfg.methods]):
        _method_stages(bench, m, stages)
        if m in cfg.methods:
            _study_stages(bench, m, "main", stages)
            # its validated row as soon as its run is trained: a bench cut short (a week on two cores) has the
            # validated comparison of every method it trained, not of none
            for t in tasks:
                stages += validation_stages(bench, t, m)
    for t in tasks:  # the external policies' rows (`ppsmm.bench.extra_policies`): one evaluation each
        stages += extra_stages(bench, t)
    _robustness_stages(bench, list(cfg.robustness), stages)
    for m in cfg.methods:
        _study_stages(bench, m, "late", stages)
    if flop_methods(cfg):
        stages += [(f"cost/{t}", lambda t=t: studies.cost(bench, t)) for t in tasks]
    _budget_stages(bench, stages)
    _grasp_stages(bench, stages)
    return stages


def _study_stages(bench: Bench, method: str, phase: str, stages: list[Stage]) -> None:
    """`method`'s registered studies at `phase`, each over every task."""
    for study in studies_of(method, phase):
        for t in bench.cfg.tasks:
            stages.extend(study.stages(bench, t))


def _method_stages(bench: Bench, method: str, stages: list[Stage]) -> None:
    """`method`'s training (if it owns a run), main evaluation and latency on every task."""
    for t in bench.cfg.tasks:
        if run_owner(method) == method and needs_training(method):
            stages.append((f"train/{t}/{method}", lambda t=t: bench.train(t, method, need_run=False)))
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
