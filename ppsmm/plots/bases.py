"""Compare base checkpoints task by task from their evaluation JSONs (`ppsmm eval` / `pretrain-base --eval-episodes`).

    python -m ppsmm.plots.bases --run "8k=results/base-suite" --run "16k=ppsmm/assets/base/eval" \
        --out results/figures/base-runs.png

Each `--run NAME=PATH[,PATH...]` names one base; a PATH is an evaluation JSON or a folder of them. Only the
evaluations of the base alone are read (`method == "base"`, unperturbed), one per task.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ppsmm.checkpoint import read_json
from ppsmm.plots.figures import grouped_success_bars
from ppsmm.specs import SpecError

TARGET = 0.8  # issue 5: at least 80% on every pretraining-suite task


def load_run(paths: list[Path]) -> dict[str, dict]:
    """task -> evaluation dict of the base alone, from JSON files and folders of them."""
    files = [f for p in paths for f in (sorted(p.glob("*.json")) if p.is_dir() else [p])]
    results: dict[str, dict] = {}
    for f in files:
        r = read_json(f)
        if not {"task", "success_rate", "ci95"} <= set(r) or r.get("method") != "base" or r.get("perturb_at"):
            continue  # base_eval.json, pretrain.json, other methods, perturbed runs
        if r["task"] in results:
            raise SpecError(f"{f}: a second evaluation of task {r['task']!r} in the same run")
        results[r["task"]] = r
    if not results:
        raise SpecError(f"{', '.join(map(str, paths))}: expected evaluation JSONs of the base, found none")
    # The suite's tasks first, then the target tasks (Marble, Phone) the proxies exist for.
    return dict(sorted(results.items(), key=lambda kv: (not kv[0].startswith("pre-"), kv[0])))


def parse_run(spec: str) -> tuple[str, list[Path]]:
    name, sep, paths = spec.partition("=")
    if not sep or not name or not paths:
        raise SpecError(f"--run: expected NAME=PATH[,PATH...], got {spec!r}")
    missing = [p for p in paths.split(",") if not Path(p).exists()]
    if missing:
        raise SpecError(f"--run {name}: no such file or folder: {', '.join(missing)}")
    return name, [Path(p) for p in paths.split(",")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help="NAME=PATH[,PATH...] (repeatable)")
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--title", default="the base alone, 100 episodes per task (seeds 1000-1099), Wilson 95%")
    args = parser.parse_args(argv)
    try:
        groups = {name: load_run(paths) for name, paths in map(parse_run, args.run)}
    except SpecError as err:
        parser.exit(2, f"error: {err}\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    grouped_success_bars(groups, args.title, args.out, target=TARGET)
    for name, results in groups.items():
        print(name + ": " + ", ".join(f"{t} {100 * r['success_rate']:.0f}%" for t, r in results.items()))
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
