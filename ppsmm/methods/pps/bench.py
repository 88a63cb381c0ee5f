"""PPS's studies in the bench (`ppsmm.bench.contrib`): the gamma sweep, its task proxy alone, velocity alignment
along the steered paths (with the LoRA-tuned base beside it), the steering upper bound with a privileged task
proxy, and the first-chunk picks. Each study is a function of a `ppsmm.bench.runner.Bench` (its configuration,
ledger, keys and runs) that records its result under a key over everything it depends on; the stage names are the
ledger's, unchanged since the bench named them itself."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from ppsmm.bench.config import HELD_OUT_SEED, run_owner, stage_key, velocity_field_owner
from ppsmm.bench.contrib import BENCH_STUDIES, BenchStudy, Stage
from ppsmm.measure import alignment as velocity_alignment, frame_sample, steered_path
from ppsmm.policies import BaseAlone, ChunkPolicy
from ppsmm.registry import METHODS

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench
    from ppsmm.models.flow_policy import FlowPolicy

METHOD = "pps"
# Closed-loop rows of the steering upper bound: the privileged task proxy with PPS's trained reference, and with
# the base as a perfect reference.
UPPER_BOUND_ROWS = ("pps-privileged", "pps-privileged-ref-base")


def trained_reference(bench: Bench, task: str) -> FlowPolicy:
    """The trained reference proxy of the bench's PPS run (trained first if it is not)."""
    bench.train(task, METHOD)
    return METHODS.get(METHOD)().proxies(bench.run_dir(task, METHOD), bench.base)[1]


def upper_bound(bench: Bench, task: str, row: str) -> dict:
    """PPS with the privileged task proxy (`ppsmm.diagnostics.privileged`: the scripted expert's next chunk,
    given the simulator state) at `cfg.gamma`: `row` "pps-privileged" with the PPS run's trained reference,
    "pps-privileged-ref-base" with the base as a perfect reference. How far steering this base can go."""
    from ppsmm.diagnostics.privileged import PrivilegedSteered

    learned = row == "pps-privileged"

    def make_policy() -> ChunkPolicy:
        reference = trained_reference(bench, task) if learned else None
        return PrivilegedSteered(bench.base, bench.dataset(task).instruction, reference, bench.cfg.gamma)

    parts = {"row": row, "reference": bench.train_key(task, METHOD) if learned else None, "base": bench.base_sha}
    return bench.episode_stage(f"upper-bound/{task}/{row}", task, row, make_policy, bench.cfg.gamma, parts)


def first_chunk(bench: Bench, task: str) -> dict:
    """Which object each policy's first clean chunk heads for (`ppsmm.diagnostics.first_chunk`), open loop on
    the evaluation seeds: the base, PPS's task proxy alone, the Specialist (if trained), PPS at every gamma,
    and the privileged rows at `cfg.gamma`. `{"candidates", "rows": {name: pick shares}}`."""
    from ppsmm.diagnostics.first_chunk import first_chunk_set, pick_share
    from ppsmm.diagnostics.privileged import privileged_policies

    owners = [m for m in (METHOD, "specialist") if m in bench.cfg.methods_to_train()]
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
        rows.update({f"pps@{g:g}": bench.policy(task, METHOD, g) for g in bench.cfg.gammas})
        rows.update(privileged_policies(bench.base, instruction, [bench.cfg.gamma], trained_reference(bench, task)))
        return {"candidates": picks.names, "right": picks.right.tolist(),
                "rows": {name: pick_share(policy, picks, bench.base.normalizer) for name, policy in rows.items()}}

    return bench.ledger.run(f"first-chunk/{task}", key, work)


def alignment(bench: Bench, task: str, tuned: bool = False) -> dict:
    """Velocity alignment along PPS's steered denoising paths (and the steering figure). `tuned=True` adds
    the LoRA-tuned base's velocity (tuned-base) as a separate stage, so the PPS-only part need not wait for
    that extra training."""
    from ppsmm.plots.steering import steering_figure

    parts = {METHOD: bench.train_key(task, METHOD), "gamma": bench.cfg.gamma, "frames": bench.cfg.alignment_frames,
             "shown": bench.cfg.steering_frames, "held_out": [HELD_OUT_SEED, bench.cfg.held_out_demos],
             "precision": bench.precision, "version": 3}
    if tuned:
        parts["tuned"] = bench.train_key(task, velocity_field_owner("tuned"))
    figure = bench.out / "figures" / f"steering-{task}.png"

    def work() -> dict:
        data = bench.held_out(task)  # frames of episodes no method trained on
        idx = frame_sample(data, bench.cfg.alignment_frames)
        obs = data.observation(idx)
        owners = [METHOD, velocity_field_owner("tuned")] if tuned else [METHOD]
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


def _sweep(bench: Bench, task: str) -> list[Stage]:
    """PPS at every gamma of the sweep but 0 (the base bit for bit) and the main table's."""
    return [(f"eval/{task}/pps-g{g:g}", lambda g=g: bench.evaluate(task, METHOD, g, label=f"pps-g{g:g}"))
            for g in bench.cfg.gammas if g not in (0.0, bench.cfg.gamma)]


def _diagnostics(bench: Bench, task: str) -> list[Stage]:
    return [(f"eval/{task}/{d}", lambda d=d: bench.evaluate(task, d)) for d in METHODS.get(METHOD).diagnostics]


def _alignment(bench: Bench, task: str) -> list[Stage]:
    return [(f"alignment/{task}", lambda: alignment(bench, task))]


def _tuned_alignment(bench: Bench, task: str) -> list[Stage]:
    """The base LoRA-tuned on the same demos without the new sensor (paper: tuned-base 0.890), and its cosines."""
    tuned = velocity_field_owner("tuned")
    return [(f"train/{task}/{tuned}", lambda: bench.train(task, tuned, need_run=False)),
            (f"alignment/{task}/tuned", lambda: alignment(bench, task, tuned=True))]


def _upper_bound_and_first_chunk(bench: Bench, task: str) -> list[Stage]:
    bounds = [(f"upper-bound/{task}/{row}", lambda row=row: upper_bound(bench, task, row)) for row in UPPER_BOUND_ROWS]
    return [*bounds, (f"first-chunk/{task}", lambda: first_chunk(bench, task))]


def _needs(kind: str, task: str, label: str) -> list[str] | None:
    """The runs the stages of PPS's own kinds read: the upper bound PPS's reference, the first-chunk picks the
    Specialist's too, the alignment PPS's proxies (and the LoRA-tuned base for its `tuned` pair)."""
    if kind in ("upper-bound", "first-chunk"):
        return [f"train/{task}/{METHOD}"] + ([f"train/{task}/specialist"] if kind == "first-chunk" else [])
    if kind == "alignment":
        owners = [METHOD] + ([velocity_field_owner("tuned")] if label == "tuned" else [])
        return [f"train/{task}/{run_owner(o)}" for o in owners]
    return None


for _name, _study in {"pps-gamma-sweep": BenchStudy(METHOD, "main", _sweep),
                      "pps-diagnostics": BenchStudy(METHOD, "main", _diagnostics),
                      "pps-alignment": BenchStudy(METHOD, "main", _alignment, _needs),
                      "pps-tuned-alignment": BenchStudy(METHOD, "late", _tuned_alignment),
                      "pps-upper-bound": BenchStudy(METHOD, "late", _upper_bound_and_first_chunk)}.items():
    BENCH_STUDIES.register(_name)(_study)
