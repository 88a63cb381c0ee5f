"""The bench's own studies, for every method alike: grasp by grasp outcomes, chunk latency, training FLOPs (a
method's own studies are in its folder, registered in `ppsmm.bench.contrib.BENCH_STUDIES`).
Each is a function of a `ppsmm.bench.runner.Bench`: it uses the bench's configuration, ledger, keys and runs (`cfg`,
`ledger`, `train_key`, `policy`, `train`, `episode_stage`, ...) and records its study in the ledger under a key over
everything its result depends on. `ppsmm.bench.plan` calls them as stages."""
from __future__ import annotations

import dataclasses
import shutil
from typing import TYPE_CHECKING

import torch

from ppsmm.bench.config import budget_label, flop_methods, needs_training, stage_key
from ppsmm.checkpoint import read_json
from ppsmm.measure import time_policies
from ppsmm.methods.common import stage_budgets
from ppsmm.policies import BaseAlone
from ppsmm.versioning import commit_at_start

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench


def grasps(bench: Bench, task: str, label: str, step: int | None = None) -> dict:
    """How `label`'s failed episodes went, grasp by grasp (`ppsmm.diagnostics.grasps`): its evaluation's
    episodes run again with the task's per-episode detail (at training step `step` for a budget point, whose
    row is `label@step`); `identical` counts the recorded evaluation's episodes the replay matched. An
    evaluation that logged the grasp detail as it ran is counted from its own episodes instead (`replayed`
    False): the same counts, without running 100 episodes again."""
    from ppsmm.diagnostics.grasps import from_evaluation, grasp_study

    final = step is None or step >= bench.cfg.train.steps
    row, checkpoint = (label, None) if final else (budget_label(label, step), step)
    key = stage_key(train=bench.train_key(task, label), checkpoint=checkpoint, gamma=bench.cfg.gamma,
                    episodes=bench.cfg.episodes, seed_start=bench.cfg.seed_start,
                    overrides=dict(bench.cfg.task_overrides), precision=bench.precision, version=1)

    def work() -> dict:
        evaluation = bench.out / "evals" / task / f"{row}.json"
        recorded = read_json(evaluation) if evaluation.is_file() else None
        seeds = range(bench.cfg.seed_start, bench.cfg.seed_start + bench.cfg.episodes)
        own = recorded is not None and recorded.get("seeds") == list(seeds)  # this bench's episodes
        counted = from_evaluation(recorded) if own else None
        if counted is not None:
            return {"evaluation": f"eval/{task}/{row}", "commit": commit_at_start(), **counted}
        policy = bench.policy(task, label, bench.cfg.gamma, checkpoint)
        return {"evaluation": f"eval/{task}/{row}" if recorded is not None else None, "commit": commit_at_start(),
                **grasp_study(task, policy, seeds, bench.cfg.num_envs, bench.cfg.task_overrides,
                              None if recorded is None else recorded["per_episode"])}

    return bench.ledger.run(f"grasps/{task}/{row}", key, work)


def latency(bench: Bench, task: str, method: str) -> dict:
    key = stage_key(train=bench.train_key(task, method), batches=bench.cfg.latency_batches,
                    chunks=bench.cfg.latency_chunks, precision=bench.precision)

    def work() -> dict:
        data = bench.dataset(task)
        policies = {"base": BaseAlone(bench.base, data.instruction)}
        if needs_training(method):
            policies[method] = bench.policy(task, method, bench.cfg.gamma)
        result = time_policies(policies, data, bench.cfg.latency_batches, bench.cfg.latency_chunks)
        result["threads"], result["precision"] = torch.get_num_threads(), bench.precision
        return result

    return bench.ledger.run(f"latency/{task}/{method}", key, work)


def cost(bench: Bench, task: str) -> dict:
    """FLOPs of one training step of each stage of the methods that report them (`Method.reports_flops`, those
    this bench trains), counted by a
    one-step training of the same configuration in a scratch folder (so stages trained before steps were
    counted get a figure too): `{method: {stage: flops}}`."""
    methods = flop_methods(bench.cfg)
    key = stage_key(**{m: bench.train_key(task, m) for m in methods}, version=1)

    def work() -> dict:
        out = {}
        for method in methods:
            scratch = bench.out / "scratch" / f"cost-{task}-{method}"
            shutil.rmtree(scratch, ignore_errors=True)
            bench.train_into(task, method, scratch, dataclasses.replace(
                bench.cfg.run_train(method), steps=1, snapshot_steps=(), count_flops=True))
            out[method] = {stage: b.get("flops_per_step") for stage, b in stage_budgets(scratch).items()}
            shutil.rmtree(scratch, ignore_errors=True)
        return out

    return bench.ledger.run(f"cost/{task}", key, work)


