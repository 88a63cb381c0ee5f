"""First-chunk pick analysis: where does a policy's first clean action chunk head, open loop, no rollout?

For each seed, the scripted expert's first chunk toward each candidate object (every phone on Phone, every marble
on Marble) is rolled out on a copy of the simulator from the same initial state; a policy's first chunk (the
evaluation's own initial noise for that seed) is classified by its nearest candidate in the base's normalised
action space (L2 over the whole chunk). Reported per policy: the share of seeds whose chunk heads for the right
object, and how often each candidate won. The right candidate is the one nearest the expert's own first chunk:
the ringing phone on Phone (exactly: distance 0); on Marble the marble the expert goes for, which may switch
within a chunk as it re-picks the nearest one. Cheap: one batched `act` per policy.

    python -m ppsmm.diagnostics.first_chunk --task phone --run RUN --specialist MODEL --out first_chunk.json
"""
from __future__ import annotations

import argparse
import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ppsmm.envs import make_task
from ppsmm.evaluation import PRIVILEGED, chunk_noise, reads_privileged
from ppsmm.models.flow_policy import ActionNormalizer
from ppsmm.policies import ChunkPolicy
from ppsmm.registry import TASKS

DEFAULT_GAMMAS = "0,0.2,0.4,0.6,0.8,1.0"


@dataclass
class FirstChunkSet:
    """The initial states of `seeds` (S of them) with the expert's candidate first chunks.

    Attributes:
        obs: the initial observations `{key: (S, ...)}` (sensors only, as every policy sees them).
        privileged: the env's `privileged()` entries `{key: (S, ...)}`, given only to a privileged policy.
        candidates: `(S, N, H, A)` physical expert chunks toward each of the N candidate objects.
        names: the N candidate object names; right: `(S,)` index of the right candidate for each seed.
    """

    seeds: list[int]
    obs: dict[str, np.ndarray]
    privileged: dict[str, np.ndarray]
    candidates: np.ndarray
    names: list[str]
    right: np.ndarray


def candidate_chunks(env: Any) -> tuple[list[str], np.ndarray]:
    """(object names, `(N, H, A)` expert chunks toward each object) for an env just reset.

    Every candidate copies the env's privileged expert (same style: speed, hover height, jitter) and only swaps its
    target, so the N chunks differ by where they head and nothing else."""
    expert = env.privileged_expert()
    if not hasattr(expert, "target") or not hasattr(env, "objects"):
        raise TypeError(f"{type(env).__name__}: first-chunk candidates need an object task with a pick expert "
                        f"(`objects` and `expert.target`), got expert {type(expert).__name__}")
    chunks = []
    for obj in env.objects.values():
        toward = copy.deepcopy(expert)
        toward.target = lambda task, obj=obj: obj  # noqa: E731 (the expert's target hook takes the task)
        chunks.append(env.expert_chunk(toward))
    return list(env.objects), np.stack(chunks)


def first_chunk_set(task: str, seeds: Sequence[int], normalizer: ActionNormalizer) -> FirstChunkSet:
    """Reset `task` at each seed and gather its observation, privileged state and candidate chunks; the right
    candidate is the one `classify` assigns the expert's own chunk to (in `normalizer`'s space)."""
    env = make_task(task)
    obs, privileged, candidates, names = [], [], [], []
    try:
        for seed in seeds:
            obs.append(env.reset(seed=int(seed))[0])
            privileged.append(env.privileged())
            names, chunks = candidate_chunks(env)
            candidates.append(chunks)
    finally:
        env.close()
    stack = lambda rows: {k: np.stack([r[k] for r in rows]) for k in rows[0]}  # noqa: E731
    privileged_rows, candidate_rows = stack(privileged), np.stack(candidates)
    right = classify(privileged_rows["expert_chunk"], candidate_rows, normalizer)[0]
    return FirstChunkSet(list(seeds), stack(obs), privileged_rows, candidate_rows, names, right)


def classify(chunks: np.ndarray, candidates: np.ndarray, normalizer: ActionNormalizer) -> tuple[np.ndarray, np.ndarray]:
    """(`(S,)` index of the nearest candidate, `(S, N)` distances) for physical chunks `(S, H, A)` and candidates
    `(S, N, H, A)`, by L2 in the normalised representation (where every action dimension has unit scale)."""
    if chunks.shape != candidates[:, 0].shape:
        raise ValueError(f"chunks {chunks.shape} and candidates {candidates.shape} must be (S, H, A), (S, N, H, A)")
    a = normalizer.normalize(torch.as_tensor(chunks, dtype=torch.float32))
    c = normalizer.normalize(torch.as_tensor(candidates, dtype=torch.float32))
    dist = (c - a[:, None]).flatten(2).norm(dim=-1).numpy()
    return dist.argmin(1), dist


def first_chunks(policy: ChunkPolicy, data: FirstChunkSet, batch_size: int = 50) -> np.ndarray:
    """`(S, H, A)` physical first chunks of `policy`, with each seed's evaluation noise for chunk 0."""
    spec, out = policy.action_spec, []
    for lo in range(0, len(data.seeds), batch_size):
        part = slice(lo, lo + batch_size)
        obs = {k: v[part] for k, v in data.obs.items()}
        if reads_privileged(policy):  # as `run_episodes` does: only a policy that asks gets the simulator state
            obs.update({PRIVILEGED + k: v[part] for k, v in data.privileged.items()})
        noise = torch.stack([chunk_noise(s, 0, spec.horizon, spec.dim) for s in data.seeds[part]])
        out.append(np.asarray(policy.act(obs, noise), dtype=np.float32))
    return np.concatenate(out)


def pick_share(policy: ChunkPolicy, data: FirstChunkSet, normalizer: ActionNormalizer) -> dict:
    """`{right_share, picks {name: count}, right_distance, nearest_distance, per_seed}` of `policy` over `data`
    (distances: mean normalised L2 to the right candidate and to the nearest one; per_seed: each seed's pick)."""
    pick, dist = classify(first_chunks(policy, data), data.candidates, normalizer)
    seeds = np.arange(len(data.seeds))
    return {"right_share": float(np.mean(pick == data.right)),
            "picks": {name: int(np.sum(pick == i)) for i, name in enumerate(data.names)},
            "right_distance": float(dist[seeds, data.right].mean()), "nearest_distance": float(dist.min(1).mean()),
            "per_seed": [data.names[i] for i in pick]}


def policies(args: argparse.Namespace, base: Any, instruction: str) -> dict[str, ChunkPolicy]:
    """Every row the options ask for, by name (base, task proxy alone, Specialist, PPS, the privileged rows)."""
    from ppsmm.diagnostics.privileged import load_proxies, parse_gammas, privileged_policies
    from ppsmm.methods.pps.policy import Steered
    from ppsmm.methods.shared import ProxyAlone
    from ppsmm.policies import BaseAlone

    gammas = parse_gammas(args.gammas)
    task_proxy, reference = load_proxies(base, args.run, args.task_proxy, args.reference)
    rows: dict[str, ChunkPolicy] = {"base": BaseAlone(base, instruction)}
    if task_proxy is not None:
        rows["task-proxy"] = ProxyAlone(task_proxy, base.normalizer)
    if args.specialist is not None:
        rows["specialist"] = ProxyAlone.load(args.specialist)
    if task_proxy is not None and reference is not None:
        rows.update({f"pps@{g}": Steered(base, instruction, task_proxy, reference, g) for g in gammas})
    rows.update(privileged_policies(base, instruction, gammas, reference))
    return rows


def main(argv: list[str] | None = None) -> None:
    from ppsmm.diagnostics.privileged import add_common_arguments

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_common_arguments(p, DEFAULT_GAMMAS)
    p.add_argument("--specialist", type=Path, default=None, help="a Specialist model folder")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    import json
    import time

    from ppsmm.bases import make_base
    from ppsmm.checkpoint import write_json

    base = make_base(args.base)
    data = first_chunk_set(args.task, range(args.seed_start, args.seed_start + args.episodes), base.normalizer)
    results: dict[str, Any] = {"task": args.task, "seeds": data.seeds, "candidates": data.names,
                               "right": data.right.tolist(), "rows": {}}
    for name, policy in policies(args, base, TASKS.get(args.task).instruction).items():
        start = time.perf_counter()
        results["rows"][name] = {**pick_share(policy, data, base.normalizer),
                                 "seconds": round(time.perf_counter() - start, 2)}
        summary = {k: v for k, v in results["rows"][name].items() if k != "per_seed"}
        print(f"{name:30s} {json.dumps(summary)}", flush=True)
        write_json(args.out, results)


if __name__ == "__main__":
    main()
