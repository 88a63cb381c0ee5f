"""The bench's studies: the stages that measure its trained runs beyond their closed-loop evaluations (steering's
upper bound, first-chunk picks, grasp by grasp outcomes, chunk latency, training FLOPs, velocity alignment).
`Studies` is a part of `ppsmm.bench.runner.Bench` kept in its own file; its methods use the bench's configuration,
ledger, keys and runs (`cfg`, `ledger`, `train_key`, `policy`, `train`, `_episodes`, ...), and record each study in
the ledger under a key over everything its result depends on."""
from __future__ import annotations

import dataclasses
import shutil
from typing import TYPE_CHECKING

import numpy as np
import torch

from ppsmm.bench.config import FLOP_METHODS, HELD_OUT_SEED, budget_label, needs_training, stage_key, \
    velocity_field_owner
from ppsmm.checkpoint import read_json
from ppsmm.measure import alignment, frame_sample, steered_path, time_policies
from ppsmm.methods.common import stage_budgets
from ppsmm.policies import BaseAlone, ChunkPolicy
from ppsmm.registry import METHODS
from ppsmm.versioning import commit_at_start

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench


class Studies:
    """Stage methods of `Bench` that study trained runs (mixed into it; not built on its own)."""

    def upper_bound(self: Bench, task: str, row: str) -> dict:
        """PPS with the privileged task proxy (`ppsmm.diagnostics.privileged`: the scripted expert's next chunk,
        given the simulator state) at `cfg.gamma`: `row` "pps-privileged" with the PPS run's trained reference,
        "pps-privileged-ref-base" with the base as a perfect reference. How far steering this base can go."""
        from ppsmm.diagnostics.privileged import PrivilegedSteered

        learned = row == "pps-privileged"

        def make_policy() -> ChunkPolicy:
            reference = self._pps_reference(task) if learned else None
            return PrivilegedSteered(self.base, self.dataset(task).instruction, reference, self.cfg.gamma)

        parts = {"row": row, "reference": self.train_key(task, "pps") if learned else None, "base": self.base_sha}
        return self._episodes(f"upper-bound/{task}/{row}", task, row, make_policy, self.cfg.gamma, parts)

    def first_chunk(self: Bench, task: str) -> dict:
        """Which object each policy's first clean chunk heads for (`ppsmm.diagnostics.first_chunk`), open loop on
        the evaluation seeds: the base, PPS's task proxy alone, the Specialist (if trained), PPS at every gamma,
        and the privileged rows at `cfg.gamma`. `{"candidates", "rows": {name: pick shares}}`."""
        from ppsmm.diagnostics.first_chunk import first_chunk_set, pick_share
        from ppsmm.diagnostics.privileged import privileged_policies

        owners = [m for m in ("pps", "specialist") if m in self.cfg.methods_to_train()]
        parts = {m: self.train_key(task, m) for m in owners}
        key = stage_key(**parts, gammas=self.cfg.gammas, gamma=self.cfg.gamma, episodes=self.cfg.episodes,
                        seed_start=self.cfg.seed_start, base=self.base_sha, precision=self.precision, version=1)

        def work() -> dict:
            seeds = range(self.cfg.seed_start, self.cfg.seed_start + self.cfg.episodes)
            picks = first_chunk_set(task, seeds, self.base.normalizer)
            instruction = self.dataset(task).instruction
            rows: dict[str, ChunkPolicy] = {"base": BaseAlone(self.base, instruction),
                                            "task-proxy": self.policy(task, "task-proxy", self.cfg.gamma)}
            if "specialist" in owners:
                rows["specialist"] = self.policy(task, "specialist", self.cfg.gamma)
            rows.update({f"pps@{g:g}": self.policy(task, "pps", g) for g in self.cfg.gammas})
            rows.update(privileged_policies(self.base, instruction, [self.cfg.gamma], self._pps_reference(task)))
            return {"candidates": picks.names, "right": picks.right.tolist(),
                    "rows": {name: pick_share(policy, picks, self.base.normalizer) for name, policy in rows.items()}}

        return self.ledger.run(f"first-chunk/{task}", key, work)

    def grasps(self: Bench, task: str, label: str, step: int | None = None) -> dict:
        """How `label`'s failed episodes went, grasp by grasp (`ppsmm.diagnostics.grasps`): its evaluation's
        episodes run again with the task's per-episode detail (at training step `step` for a budget point, whose
        row is `label@step`); `identical` counts the recorded evaluation's episodes the replay matched. An
        evaluation that logged the grasp detail as it ran is counted from its own episodes instead (`replayed`
        False): the same counts, without running 100 episodes again."""
        from ppsmm.diagnostics.grasps import from_evaluation, grasp_study

        final = step is None or step >= self.cfg.train.steps
        row, checkpoint = (label, None) if final else (budget_label(label, step), step)
        key = stage_key(train=self.train_key(task, label), checkpoint=checkpoint, gamma=self.cfg.gamma,
                        episodes=self.cfg.episodes, seed_start=self.cfg.seed_start,
                        overrides=dict(self.cfg.task_overrides), precision=self.precision, version=1)

        def work() -> dict:
            evaluation = self.out / "evals" / task / f"{row}.json"
            recorded = read_json(evaluation) if evaluation.is_file() else None
            seeds = range(self.cfg.seed_start, self.cfg.seed_start + self.cfg.episodes)
            own = recorded is not None and recorded.get("seeds") == list(seeds)  # this bench's episodes
            counted = from_evaluation(recorded) if own else None
            if counted is not None:
                return {"evaluation": f"eval/{task}/{row}", "commit": commit_at_start(), **counted}
            policy = self.policy(task, label, self.cfg.gamma, checkpoint)
            return {"evaluation": f"eval/{task}/{row}" if recorded is not None else None, "commit": commit_at_start(),
                    **grasp_study(task, policy, seeds, self.cfg.num_envs, self.cfg.task_overrides,
                                 None if recorded is None else recorded["per_episode"])}

        return self.ledger.run(f"grasps/{task}/{row}", key, work)

    def latency(self: Bench, task: str, method: str) -> dict:
        key = stage_key(train=self.train_key(task, method), batches=self.cfg.latency_batches,
                        chunks=self.cfg.latency_chunks, precision=self.precision)

        def work() -> dict:
            data = self.dataset(task)
            policies = {"base": BaseAlone(self.base, data.instruction)}
            if needs_training(method):
                policies[method] = self.policy(task, method, self.cfg.gamma)
            result = time_policies(policies, data, self.cfg.latency_batches, self.cfg.latency_chunks)
            result["threads"], result["precision"] = torch.get_num_threads(), self.precision
            return result

        return self.ledger.run(f"latency/{task}/{method}", key, work)

    def cost(self: Bench, task: str) -> dict:
        """FLOPs of one training step of each stage of `FLOP_METHODS` (those this bench trains), counted by a
        one-step training of the same configuration in a scratch folder (so stages trained before steps were
        counted get a figure too): `{method: {stage: flops}}`."""
        methods = [m for m in FLOP_METHODS if m in self.cfg.methods_to_train()]
        key = stage_key(**{m: self.train_key(task, m) for m in methods}, version=1)

        def work() -> dict:
            out = {}
            for method in methods:
                scratch = self.out / "scratch" / f"cost-{task}-{method}"
                shutil.rmtree(scratch, ignore_errors=True)
                self._train_into(task, method, scratch, dataclasses.replace(
                    self.cfg.run_train(method), steps=1, snapshot_steps=(), count_flops=True))
                out[method] = {stage: b.get("flops_per_step") for stage, b in stage_budgets(scratch).items()}
                shutil.rmtree(scratch, ignore_errors=True)
            return out

        return self.ledger.run(f"cost/{task}", key, work)

    def alignment(self: Bench, task: str, tuned: bool = False) -> dict:
        """Velocity alignment along PPS's steered denoising paths (and the steering figure). `tuned=True` adds
        the LoRA-tuned base's velocity (tuned-base) as a separate stage, so the PPS-only part need not wait for
        that extra training."""
        from ppsmm.plots.steering import steering_figure

        parts = {"pps": self.train_key(task, "pps"), "gamma": self.cfg.gamma, "frames": self.cfg.alignment_frames,
                 "shown": self.cfg.steering_frames, "held_out": [HELD_OUT_SEED, self.cfg.held_out_demos],
                 "precision": self.precision, "version": 3}
        if tuned:
            parts["tuned"] = self.train_key(task, velocity_field_owner("tuned"))
        figure = self.out / "figures" / f"steering-{task}.png"

        def work() -> dict:
            data = self.held_out(task)  # frames of episodes no method trained on
            idx = frame_sample(data, self.cfg.alignment_frames)
            obs = data.observation(idx)
            owners = ["pps", velocity_field_owner("tuned")] if tuned else ["pps"]
            fields = {}
            for owner in owners:
                self.train(task, owner)
                fields.update(METHODS.get(owner)().load_velocity_fields(self.run_dir(task, owner), self.base,
                                                                        data.instruction, obs))
            with torch.no_grad():
                path = steered_path(self.base, data.instruction, fields, obs, self.cfg.gamma)
            result = {"frames": idx.tolist(), "held_out_seeds": data.meta.get("attempted_seeds"),
                      "gamma": self.cfg.gamma, "cosine": alignment(path)}
            if not tuned:
                shown = np.arange(min(self.cfg.steering_frames, len(idx)))
                steering_figure(path, shown, self.base, f"{task}: steered denoising (gamma {self.cfg.gamma})", figure)
                result["figure"] = str(figure.relative_to(self.out))
            return result

        return self.ledger.run(f"alignment/{task}" + ("/tuned" if tuned else ""), stage_key(**parts), work)
