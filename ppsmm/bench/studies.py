"""The bench's studies: the stages that measure its trained runs beyond their closed-loop evaluations (steering's
upper bound, first-chunk picks, grasp by grasp outcomes, chunk latency, training FLOPs, velocity alignment).
Each is a function of a `ppsmm.bench.runner.Bench`: it uses the bench's configuration, ledger, keys and runs (`cfg`,
`ledger`, `train_key`, `policy`, `train`, `episode_stage`, ...) and records its study in the ledger under a key over
everything its result depends on. `ppsmm.bench.plan` calls them as stages."""
from __future__ import annotations

import dataclasses
import shutil
from typing import TYPE_CHECKING

import numpy as np
import torch

from ppsmm.bench.config import FLOP_METHODS, HELD_OUT_SEED, budget_label, needs_training, stage_key, \
    velocity_field_owner
from ppsmm.checkpoint import read_json
from ppsmm.measure import alignment as velocity_alignment, frame_sample, steered_path, time_policies
from ppsmm.methods.common import stage_budgets
from ppsmm.policies import BaseAlone, ChunkPolicy
from ppsmm.registry import METHODS
from ppsmm.versioning import commit_at_start

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench


def upper_bound(bench: Bench, task: str, row: str) -> dict:
    """PPS with the privileged task proxy (`ppsmm.diagnostics.privileged`: the scripted expert's next chunk,
    given the simulator state) at `cfg.gamma`: `row` "pps-privileged" with the PPS run's trained reference,
    "pps-privileged-ref-base" with the base as a perfect reference. How far steering this base can go."""
    from ppsmm.diagnostics.privileged import PrivilegedSteered

    learned = row == "pps-privileged"

    def make_policy() -> ChunkPolicy:
        reference = bench.pps_reference(task) if learned else None
        return PrivilegedSteered(bench.base, bench.dataset(task).instruction, reference, bench.cfg.gamma)

    parts = {"row": row, "reference": bench.train_key(task, "pps") if learned else None, "base": bench.base_sha}
    return bench.episode_stage(f"upper-bound/{task}/{row}", task, row, make_policy, bench.cfg.gamma, parts)


def first_chunk(bench: Bench, task: str) -> dict:
    """Which object each policy's first clean chunk heads for (`ppsmm.diagnostics.first_chunk`), open loop on
    the evaluation seeds: the base, PPS's task proxy alone, the Specialist (if trained), PPS at every gamma,
    and the privileged rows at `cfg.gamma`. `{"candidates", "rows": {name: pick shares}}`."""
    from ppsmm.diagnostics.first_chunk import first_chunk_set, pick_share
    from ppsmm.diagnostics.privileged import privileged_policies

    owners = [m for m in ("pps", "specialist") if m in bench.cfg.methods_to_train()]
    parts = {m: bench.train_key(task, m) for m in owners}
    key = stage_key(**parts, gammas=bench.cfg.gammas, gamma=bench.cfg.gamma, episodes=bench.cfg.episodes,
                    seed_start=bench.cfg.seed_start, base=bench.base_sha, precision=bench.precision, version=1)

    def work() -> dict:
        seeds = range(bench.cfg.seed_start, bench.cfg.seed_start + bench.cfg.episodes)
        picks = first_chunk_set(task, seeds, bench.base.normalizer)
        instruction = bench.dataset(task).instruction
        rows: dict[str, ChunkPolicy] = {"base": BaseAlone(bench.base, instruction),
                                        "task-proxy": bench.policy(task, "task-proxy", bench.cfg.gamma)}
        if "specialist" in owners:
            rows["specialist"] = bench.policy(task, "specialist", bench.cfg.gamma)
        rows.update({f"pps@{g:g}": bench.policy(task, "pps", g) for g in bench.cfg.gammas})
        rows.update(privileged_policies(bench.base, instruction, [bench.cfg.gamma], bench.pps_reference(task)))
        return {"candidates": picks.names, "right": picks.right.tolist(),
                "rows": {name: pick_share(policy, picks, bench.base.normalizer) for name, policy in rows.items()}}

    return bench.ledger.run(f"first-chunk/{task}", key, work)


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
    """FLOPs of one training step of each stage of `FLOP_METHODS` (those this bench trains), counted by a
    one-step training of the same configuration in a scratch folder (so stages trained before steps were
    counted get a figure too): `{method: {stage: flops}}`."""
    methods = [m for m in FLOP_METHODS if m in bench.cfg.methods_to_train()]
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


def alignment(bench: Bench, task: str, tuned: bool = False) -> dict:
    """Velocity alignment along PPS's steered denoising paths (and the steering figure). `tuned=True` adds
    the LoRA-tuned base's velocity (tuned-base) as a separate stage, so the PPS-only part need not wait for
    that extra training."""
    from ppsmm.plots.steering import steering_figure

    parts = {"pps": bench.train_key(task, "pps"), "gamma": bench.cfg.gamma, "frames": bench.cfg.alignment_frames,
             "shown": bench.cfg.steering_frames, "held_out": [HELD_OUT_SEED, bench.cfg.held_out_demos],
             "precision": bench.precision, "version": 3}
    if tuned:
        parts["tuned"] = bench.train_key(task, velocity_field_owner("tuned"))
    figure = bench.out / "figures" / f"steering-{task}.png"

    def work() -> dict:
        data = bench.held_out(task)  # frames of episodes no method trained on
        idx = frame_sample(data, bench.cfg.alignment_frames)
        obs = data.observation(idx)
        owners = ["pps", velocity_field_owner("tuned")] if tuned else ["pps"]
        fields = {}
        for owner in owners:
            bench.train(task, owner)
            fields.update(METHODS.get(owner)().load_velocity_fields(bench.run_dir(task, owner), bench.base,
                                                                    data.instruction, obs))
        with torch.no_grad():
            path = steered_path(bench.base, data.instruction, fields, obs, bench.cfg.gamma)
        result = {"frames": idx.tolist(), "held_out_seeds": data.meta.get("attempted_seeds"),
                  "gamma": bench.cfg.gamma, "cosine": velocity_alignment(path)}
        if not tuned:
            shown = np.arange(min(bench.cfg.steering_frames, len(idx)))
            steering_figure(path, shown, bench.base, f"{task}: steered denoising (gamma {bench.cfg.gamma})", figure)
            result["figure"] = str(figure.relative_to(bench.out))
        return result

    return bench.ledger.run(f"alignment/{task}" + ("/tuned" if tuned else ""), stage_key(**parts), work)
