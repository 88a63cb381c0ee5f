"""The privileged-proxy upper bound: how far can steering this base go with a task proxy that knows the answer?

The oracle task proxy reads the simulator state at the start of each chunk (the ringing phone on Phone, the marbles
and the cup on Marble) through the env's `privileged()` dict: the scripted expert's next H actions, rolled out on a
copy of the simulator. Its velocity field is the flow-matching field of that one target chunk `a*` (normalised
with the base's normaliser): on ppsmm's path `x_k = k eps + (1 - k) a`, the straight line through `x` at time `k`
that ends at `a*` has `d x / d k = (x - a*) / k` (the `(x1 - x) / (1 - t)` of the t = 1 - k convention, with the
sign of d/dk = -d/dt). Euler from any noise lands on `a*` at k = 0. Rows measured with it:

- `privileged`: the oracle alone (the expert's chunk, replanned every `execute_steps`);
- `pps-privileged-ref-base@G`: `v_base + G (v_priv - v_base)`, a perfect reference;
- `pps-privileged@G`: `v_base + G (v_priv - v_ref)` with a PPS run's trained reference proxy.

    python -m ppsmm.diagnostics.privileged --task phone --gammas 0.4,1.0 --episodes 100 --out priv.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ppsmm import flow
from ppsmm.bases.interface import BasePolicy
from ppsmm.evaluation import PRIVILEGED, count_outcomes, run_episodes
from ppsmm.fusion import to_tensors
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy
from ppsmm.policies import ChunkPolicy, Obs
from ppsmm.precision import autocast
from ppsmm.registry import TASKS
from ppsmm.specs import ActionSpec, SpecError, check_compatible
from ppsmm.steering import check_strength, steered_velocity
from ppsmm.vector_env import VectorTask

TARGET_KEY = PRIVILEGED + "expert_chunk"
"""`(B, H, A)` physical actions of the scripted expert from the chunk's start state (`TableTopTask.privileged`)."""
MIN_TIME = 1e-6
"""The field is singular at k = 0 (every x maps to a*); the sampler never evaluates there, a caller might."""
EVAL_SEEDS = range(1000, 1100)


def privileged_velocity(target: torch.Tensor) -> flow.VelocityFn:
    """`v(x, k) = (x - target) / k` for a normalised target chunk `(B, H, A)`: Euler from any `x` at k = 1 ends on
    `target` at k = 0 (the last step is `x - (x - target)`)."""
    def velocity(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if x.shape != target.shape:
            raise SpecError(f"x: expected the target's shape {tuple(target.shape)}, got {tuple(x.shape)}")
        kk = k.to(x.dtype).clamp_min(MIN_TIME).reshape(-1, *([1] * (x.dim() - 1)))
        return (x - target) / kk

    return velocity


def target_chunk(obs: Obs, normalizer: ActionNormalizer, action_spec: ActionSpec) -> torch.Tensor:
    """The expert's chunk `obs[TARGET_KEY]` `(B, H, A)` in the normalised representation, checked against the spec."""
    if TARGET_KEY not in obs:
        raise SpecError(f"obs is missing {TARGET_KEY!r} (run through ppsmm.evaluation with a policy whose "
                        f"reads_privileged is True); got keys {sorted(obs)}")
    actions = torch.as_tensor(np.asarray(obs[TARGET_KEY]), dtype=torch.float32)
    expected = (action_spec.horizon, action_spec.dim)
    if actions.dim() != 3 or tuple(actions.shape[1:]) != expected:
        raise SpecError(f"{TARGET_KEY}: expected (B, {expected[0]}, {expected[1]}), got {tuple(actions.shape)}")
    return normalizer.normalize(actions)


class PrivilegedAlone(ChunkPolicy):
    """The oracle task proxy sampled on its own: the scripted expert's chunk, through the flow sampler."""

    reads_privileged = True

    def __init__(self, normalizer: ActionNormalizer, action_spec: ActionSpec, denoising_steps: int = 10):
        self.normalizer, self.action_spec, self.denoising_steps = normalizer, action_spec, denoising_steps

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        field = privileged_velocity(target_chunk(obs, self.normalizer, self.action_spec))
        return self.normalizer.unnormalize(flow.sample(field, noise.float(), self.denoising_steps)).numpy()


class PrivilegedSteered(ChunkPolicy):
    """PPS with the oracle as task proxy: `v_base + gamma (v_priv - v_ref)` at every denoising step.

    `reference=None` is a perfect reference (the base itself, queried once per step); otherwise a trained reference
    proxy (e.g. a PPS run's), whose encoders and action expert run under bf16 autocast when `bf16`.
    """

    reads_privileged = True

    def __init__(self, base: BasePolicy, instruction: str, reference: FlowPolicy | None, steering_strength: float,
                 bf16: bool | None = None):
        if reference is not None:  # (A1): the oracle acts in the base's representation by construction, a proxy
            check_compatible("base", base.action_spec, base.schedule, "reference_proxy", reference.action_spec,
                             reference.schedule)
        self.base, self.instruction, self.reference = base, instruction, reference
        bf16 = base.bf16 if bf16 is None else bf16
        self.gamma, self.bf16, self.action_spec = check_strength(steering_strength), bf16, base.action_spec

    def _reference_fn(self, obs: Obs) -> flow.VelocityFn | None:
        if self.reference is None:
            return None
        tensors = to_tensors(obs, keys=self.reference.obs_encoder.keys)
        with autocast(next(iter(tensors.values())).device, self.bf16):
            cond = self.reference.condition(tensors)

        def velocity(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
            with autocast(x.device, self.bf16):
                return self.reference.velocity(x, k, cond).float()

        return velocity

    @torch.no_grad()
    def velocity_fn(self, obs: Obs) -> flow.VelocityFn:
        base_fn = self.base.velocity_fn(obs, [self.instruction] * next(iter(obs.values())).shape[0])
        priv_fn = privileged_velocity(target_chunk(obs, self.base.normalizer, self.action_spec))
        ref_fn = self._reference_fn(obs)

        def velocity(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
            v_base = base_fn(x, k)
            v_ref = v_base if ref_fn is None else ref_fn(x, k)
            return steered_velocity(v_base, priv_fn(x, k), v_ref, self.gamma)

        return velocity

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        x = flow.sample(self.velocity_fn(obs), noise, self.base.schedule.denoising_steps)
        return self.base.to_physical(x).numpy()


def privileged_policies(base: BasePolicy, instruction: str, gammas: list[float],
                        reference: FlowPolicy | None) -> dict[str, ChunkPolicy]:
    """The rows of this diagnostic by name: the oracle alone, then PPS with it at each gamma, with the base as the
    reference and (when given) with the trained `reference`."""
    rows: dict[str, ChunkPolicy] = {
        "privileged": PrivilegedAlone(base.normalizer, base.action_spec, base.schedule.denoising_steps)}
    for gamma in gammas:
        rows[f"pps-privileged-ref-base@{gamma}"] = PrivilegedSteered(base, instruction, None, gamma)
        if reference is not None:
            rows[f"pps-privileged@{gamma}"] = PrivilegedSteered(base, instruction, reference, gamma)
    return rows


def load_proxies(base: BasePolicy, run: Path | None = None, task_proxy: Path | None = None,
                 reference: Path | None = None) -> tuple[FlowPolicy | None, FlowPolicy | None]:
    """(task proxy, reference proxy) of a PPS run directory (`run`), or from model folders written by
    `ppsmm.diagnostics.stage2` (`task_proxy`, `reference`); each checked to act in the base's actions."""
    from ppsmm.methods.shared import load_proxy
    from ppsmm.registry import METHODS

    if run is not None:
        if task_proxy is not None or reference is not None:
            raise ValueError("--run: give a PPS run directory or --task-proxy/--reference model folders, not both")
        return METHODS.get("pps")().proxies(run, base)
    return (load_proxy(task_proxy, base, "task_proxy") if task_proxy is not None else None,
            load_proxy(reference, base, "reference_proxy") if reference is not None else None)


def closed_loop(task: str, policy: ChunkPolicy, seeds: list[int], out: Path, key: Mapping, num_envs: int = 2) -> dict:
    """Episodes of `task` on `seeds` in subprocess envs (resumable in the JSONL `out`, keyed by `key`): successes and
    the task's outcome labels."""
    from ppsmm.episode_log import EpisodeLog
    with VectorTask(task, {}, min(num_envs, len(seeds))) as pool:
        rows = run_episodes(pool, policy, seeds, pool.num_envs, EpisodeLog(out, dict(key)), desc=out.stem)
    return {"episodes": len(rows), "success": sum(bool(r["success"]) for r in rows),
            "success_rate": sum(bool(r["success"]) for r in rows) / max(len(rows), 1),
            "outcomes": count_outcomes(rows)}


def parse_gammas(text: str) -> list[float]:
    """`"0.4,1.0" -> [0.4, 1.0]`, each a valid steering strength."""
    return [check_strength(float(g)) for g in text.split(",") if g.strip()]


def add_common_arguments(p: argparse.ArgumentParser, gammas: str) -> None:
    """The options both diagnostics share (task, proxies, seeds, gammas, base, output)."""
    p.add_argument("--task", choices=("phone", "marble"), default="phone", help="target task (default phone)")
    p.add_argument("--run", type=Path, default=None, help="a PPS run directory (its task and reference proxies)")
    p.add_argument("--task-proxy", type=Path, default=None, help="a task-proxy model folder (instead of --run)")
    p.add_argument("--reference", type=Path, default=None, help="a reference-proxy model folder (instead of --run)")
    p.add_argument("--episodes", type=int, default=100, help="seeds from --seed-start (default 100)")
    p.add_argument("--seed-start", type=int, default=EVAL_SEEDS.start, help="first seed (default 1000)")
    p.add_argument("--gammas", default=gammas, help=f"steering strengths (default {gammas})")
    p.add_argument("--base", default=None, help="base: checkpoint folder or ws://HOST:PORT (default: shipped)")
    p.add_argument("--out", type=Path, required=True, help="result JSON")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(p, "0.4,1.0")
    p.add_argument("--num-envs", type=int, default=2, help="subprocess environments (default 2)")
    p.add_argument("--rows", default="*", help="shell pattern of the rows to run (default all), e.g. 'pps-*'")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import fnmatch

    from ppsmm.bases import make_base
    from ppsmm.checkpoint import write_json

    base = make_base(args.base)
    reference = load_proxies(base, args.run, args.task_proxy, args.reference)[1]
    instruction = TASKS.get(args.task).instruction
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    results = json.loads(args.out.read_text()) if args.out.is_file() else {}
    for name, policy in privileged_policies(base, instruction, parse_gammas(args.gammas), reference).items():
        if not fnmatch.fnmatchcase(name, args.rows):
            continue
        learned_ref = name.startswith("pps-privileged@")  # only these rows depend on the trained reference
        key = {"diagnostic": "privileged", "task": args.task, "row": name, "base": base.fingerprint(),
               "reference": str(args.run or args.reference) if learned_ref else None}
        log = args.out.with_name(f"{args.out.stem}-{name}.jsonl")
        results[name] = closed_loop(args.task, policy, seeds, log, key, args.num_envs)
        print(name, json.dumps(results[name]), flush=True)
        write_json(args.out, results)


if __name__ == "__main__":
    main()
