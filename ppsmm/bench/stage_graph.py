"""Which finished stages a bench stage needs, from the stage names of the plan (`Bench.plan`): data before
training, training before what evaluates or measures the trained run. An executor that runs stages out of plan
order (`ppsmm.bench.ray_executor`) waits on these; the ledger still decides what is already done."""
from __future__ import annotations

import re
from typing import Mapping, Sequence

from ppsmm.bench.config import needs_training, run_owner
from ppsmm.bench.contrib import study_needs
from ppsmm.bench.extra_policies import PREFIX as EXTRA_PREFIX
from ppsmm.bench.validation import SUFFIX as VALIDATED
from ppsmm.registry import METHODS, RegistryError

# Row labels the plan derives from a method's label: `<m>-perturbed` (robustness), `<m>@<step>` (budget axis),
# `<m>-g<gamma>` (a steering-strength sweep); each evaluates the run of `<m>`.
# `<m>-validated` (the validation protocol's choice, `ppsmm.bench.validation`).
_DERIVED = (re.compile(r"@\d+$"), re.compile(r"-perturbed$"), re.compile(r"-validated$"), re.compile(r"-g[0-9.eE+-]+$"))


def label_owner(label: str) -> str | None:
    """The method whose run an evaluation row `label` loads, or None if the label names no registered method."""
    for candidate in _candidates(label):
        try:
            return run_owner(candidate)
        except RegistryError:
            continue
    return None


def _candidates(label: str) -> list[str]:
    out = [label]
    for pattern in _DERIVED:
        label = pattern.sub("", label)
        out.append(label)
    return out


def dependencies(names: Sequence[str]) -> dict[str, list[str]]:
    """`{stage: [stages it needs]}` over the plan `names` (in plan order); only stages in `names` are listed, so a
    partial plan (`--only`) waits on nothing it does not run. A stage of a kind this module does not know waits on
    every stage planned before it (the in-process order)."""
    planned = set(names)
    out = {}
    for i, name in enumerate(names):
        needs = _needs(name)
        if needs is not None and name.startswith("eval/") and name.endswith(VALIDATED):  # its candidates first
            _, task, label = name.split("/", 2)
            method = label[:-len(VALIDATED)]
            needs += [n for n in names if n.startswith((f"validate/{task}/{method}@", f"validate/{task}/{method}-g"))]
        out[name] = list(names[:i]) if needs is None else [n for n in needs if n in planned and n != name]
    return out


def _needs(name: str) -> list[str] | None:
    kind, _, rest = name.partition("/")
    task, _, label = rest.partition("/")
    data = [f"data/{task}"]
    if kind == "data":
        return []
    if kind == "cost":  # one-step trainings of its own in a scratch folder
        return data
    if kind == "train":  # and the runs it adopts a stage from (`Method.adopts_stages`), when they are planned
        return data + [f"train/{task}/{owner}" for owner in _adopted_from(label)]
    if kind in ("eval", "latency", "grasps", "validate"):  # a grasp study compares with its row's evaluation
        owner = label_owner(label)
        if owner is None:  # an external checkpoint's evaluation reads nothing the bench makes
            return [] if kind == "eval" and label.startswith(EXTRA_PREFIX) else None
        return (data + ([f"train/{task}/{owner}"] if needs_training(owner) else [])
                + ([f"eval/{task}/{label}"] if kind == "grasps" else []))
    owned = study_needs(kind, task, label)  # a method's own study (`ppsmm.bench.contrib.BenchStudy.needs`)
    return None if owned is None else data + owned


def _adopted_from(method: str) -> list[str]:
    try:
        return sorted(set(METHODS.get(method).adopts_stages.values()))
    except RegistryError:
        return []


def dependency_order(names: Sequence[str], needs: dict[str, list[str]]) -> list[str]:
    """`names` in plan order, except that a stage is moved after what it needs (a robustness row of a baseline
    may be planned before that baseline's training), so an executor can submit each after its dependencies."""
    placed: set[str] = set()
    order: list[str] = []

    def place(name: str) -> None:
        if name in placed:
            return
        placed.add(name)
        for need in needs[name]:
            place(need)
        order.append(name)

    for name in names:
        place(name)
    return order


def run_grouped(names: Sequence[str], needs: Mapping[str, Sequence[str]]) -> list[str]:
    """`names` in `dependency_order`, except that every stage that loads a trained run is moved up to follow that
    run's training (the latest of the trainings it needs), as soon as what else it needs has run: a run's budget
    points, robustness row and grasp studies run beside its main evaluation, not at the end of the plan. So once a
    run's group has run, no later stage reads its folder, and a bench folder lost half-way (a machine that ends with
    its session; the records are committed, the runs are not) retrains only the runs whose groups were under way,
    not every run the late stages would read again. Stages of unknown needs (which wait on all before them) and
    stages that read no run keep their places; nothing runs before a stage it needs."""
    chosen = set(names)  # a partial plan (`--only`) orders only its own stages
    needs = {n: [d for d in needs[n] if d in chosen] for n in names}
    order = dependency_order(names, needs)
    position = {n: i for i, n in enumerate(order)}
    followers: dict[str, list[str]] = {}
    for name in order:
        trainings = [n for n in needs[name] if n.startswith("train/")]
        if not name.startswith("train/") and trainings and _needs(name) is not None:
            followers.setdefault(max(trainings, key=position.__getitem__), []).append(name)
    placed: set[str] = set()
    out: list[str] = []

    def place(name: str) -> None:
        placed.add(name)
        out.append(name)
        for follower in followers.get(name, ()):
            if follower not in placed and all(n in placed for n in needs[follower]):
                place(follower)

    for name in order:
        if name not in placed:
            place(name)
    return out
