"""How a policy's failed episodes went, grasp by grasp: the task's per-episode `detail["grasp"]` (the furthest
stage any grasp reached and on what: `tasks.grasps` for Marble and Phone) counted over the episodes that failed.

It tells apart failures the success rate and the task's outcome lump together: on Phone, "no phone lifted" splits
into a gripper that never closed, one that closed away from every phone, closed at the ringing phone and missed
it (a right choice not completed), or held a phone without lifting it. Run on an evaluation's seeds with its
policy, the episodes are that evaluation's own (each depends only on its seed and the policy), so `identical`
counts the recorded episodes replayed exactly (success, steps, outcome): the details belong to those episodes.

    python -m ppsmm.diagnostics.grasps --task phone --run RUN [--diagnostic task-proxy] [--checkpoint STEP]
        --episodes 100 --seed-start 1000 --against EVAL.json --out grasps.json [--set KEY=VALUE]
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Sequence

from ppsmm.evaluation import episodes_of, identical_to, machine_of
from ppsmm.policies import ChunkPolicy

GRASP = "grasp"
NO_DETAIL = "no grasp detail"
"""the label of a failed episode whose task gives no `detail["grasp"]` (a task without grasp tracking)."""


def failure_stages(rows: Sequence[dict]) -> dict[str, int]:
    """Failed episodes per the task's `detail["grasp"]` label, most frequent first (ties by label)."""
    counts: dict[str, int] = {}
    for r in rows:
        if not r["success"]:
            label = (r.get("detail") or {}).get(GRASP, NO_DETAIL)
            counts[label] = counts.get(label, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def grasp_study(task: str, policy: ChunkPolicy, seeds: Sequence[int], num_envs: int = 4,
                task_overrides: dict | None = None, recorded: Sequence[dict] | None = None) -> dict[str, Any]:
    """Run `policy` on `seeds` and count its failures by grasp stage.

    Returns `{episodes, successes, failures: {label: n}, identical: n | None, replayed: True, machine, per_episode:
    [{seed, success, outcome, detail}]}`; `identical` compares with `recorded` (an evaluation's `per_episode`) when
    given; `machine` is the float path the replay ran on (`ppsmm.evaluation.machine_of`), to hold against the
    recording's.
    """
    rows = episodes_of(task, policy, list(seeds), num_envs, dict(task_overrides or {}))
    return _study(rows, identical=None if recorded is None else identical_to(rows, recorded), replayed=True,
                  machine=machine_of(policy, getattr(policy, "device", "cpu")))


def from_evaluation(evaluation: dict) -> dict[str, Any] | None:
    """The grasp study of an evaluation whose every episode already carries the task's grasp detail (evaluations
    run since the tracker landed log it as they go): counted from its own rows, no replay (`replayed: False`,
    `identical: None`, the evaluation's `machine`). None when a row lacks it (an older evaluation: replay it)."""
    rows = evaluation.get("per_episode") or []
    if not rows or any(GRASP not in (r.get("detail") or {}) for r in rows):
        return None
    return _study(rows, identical=None, replayed=False, machine=evaluation.get("machine"))


def _study(rows: Sequence[dict], **fields: Any) -> dict[str, Any]:
    return {"episodes": len(rows), "successes": sum(bool(r["success"]) for r in rows),
            "failures": failure_stages(rows), **fields,
            "per_episode": [{"seed": r["seed"], "success": r["success"], "outcome": r.get("outcome"),
                             "detail": r.get("detail")} for r in rows]}


def main(argv: list[str] | None = None) -> None:
    import torch

    from ppsmm.bases import make_base
    from ppsmm.checkpoint import read_json, write_json
    from ppsmm.methods import load_run
    from ppsmm.overrides import parse_sets
    from ppsmm.policies import BaseAlone
    from ppsmm.registry import TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", type=Path, help="run directory written by `ppsmm train`")
    who.add_argument("--method", choices=["base"], help="the base alone")
    p.add_argument("--base", default=None, help="base: checkpoint folder or ws://HOST:PORT (default: shipped)")
    p.add_argument("--gamma", type=float, default=0.4)
    p.add_argument("--checkpoint", type=int, default=None, metavar="STEP")
    p.add_argument("--diagnostic", default=None, metavar="NAME", help="e.g. task-proxy")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed-start", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--against", type=Path, default=None, help="the evaluation JSON of the same policy and seeds")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                   help="task option, as for `ppsmm eval` (the evaluation's own, for --against)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    task = TASKS.get(args.task)
    base = make_base(args.base)
    if args.run is not None:
        policy, _ = load_run(args.run, base, args.gamma, task=args.task, checkpoint=args.checkpoint,
                             diagnostic=args.diagnostic)
    else:
        policy = BaseAlone(base, task.instruction)
    recorded = read_json(args.against)["per_episode"] if args.against is not None else None
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    overrides = parse_sets(args.sets)
    result = grasp_study(args.task, policy, seeds, args.num_envs, overrides, recorded)
    write_json(args.out, {"task": args.task, "run": None if args.run is None else str(args.run),
                          "task_overrides": overrides,
                          "checkpoint": args.checkpoint, "diagnostic": args.diagnostic, "gamma": args.gamma, **result})
    print(f"{args.task}: {result['successes']}/{result['episodes']} successes; failures by grasp stage "
          f"{result['failures']}" + ("" if recorded is None else f"; {result['identical']} identical to "
                                     f"{args.against}"))


if __name__ == "__main__":
    main()
