"""Audio sensitivity of a finished Phone run's networks (PPS: task proxy and reference; Specialist: itself), at the
stage's snapshots and at the end.

    python -m ppsmm.diagnostics.sensitivity --run RUN [--steps 1000,5000] [--base PATH]

Prints one JSON object: for each network at each snapshot step (`name@step`) and at the end (`name`), the
`ppsmm.diagnostics.stage2.audio_sensitivity_parts` (ratio, between-phone and between-noise variances; seeds
2000-2011 x 16 noises), so a budget axis can tell a stronger pull of the ringing phone from a collapsed noise spread,
and PPS's task proxy can be set beside the Specialist trained on the same demos (issue 21: "beside the
Specialist's, at 1k / 5k / 20k steps").
"""
from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path
from typing import Any

from ppsmm.checkpoint import read_json
from ppsmm.methods.pps.method import TASK_STAGE
from ppsmm.methods.specialist.method import STAGE as SPECIALIST_STAGE
from ppsmm.methods.run_record import RUN_JSON

# method -> {network: the stage folder holding its snapshots, or None when it has none to measure}
NETWORKS = {"pps": {"reference": None, "task_proxy": TASK_STAGE}, "specialist": {"specialist": SPECIALIST_STAGE}}


def run_method(run: Path) -> str:
    """The method recorded in `run/run.json`, checked to be one this diagnostic measures."""
    record = run / RUN_JSON
    if not record.is_file():
        raise ValueError(f"--run: expected a finished run directory with {RUN_JSON}, got {run}")
    method = read_json(record).get("method")
    if method not in NETWORKS:
        raise ValueError(f"--run: method must be one of {sorted(NETWORKS)}, got {method!r} ({record})")
    return method


def networks(run: Path, method: str, base: Any) -> dict[str, Any]:
    """The run's trained flow policies by name (eval mode)."""
    from ppsmm.registry import METHODS

    if method == "pps":
        task_proxy, reference = METHODS.get("pps")().proxies(run, base)
        return {"reference": reference.eval(), "task_proxy": task_proxy.eval()}
    return {"specialist": METHODS.get("specialist")().load(run, base, "").policy.eval()}


def measure(run: Path, steps: list[int], base: Any) -> dict[str, Any]:
    """`{"run", "method", name@step..., name...}`, each value `audio_sensitivity_parts` of that network."""
    from ppsmm.diagnostics.stage2 import audio_sensitivity_parts
    from ppsmm.train_checkpoint import load_snapshot

    method = run_method(run)
    out: dict[str, Any] = {"run": str(run), "method": method}
    for name, policy in networks(run, method, base).items():
        stage = NETWORKS[method][name]
        for step in steps if stage is not None else []:
            snapshot = load_snapshot(copy.deepcopy(policy), run / stage, step)
            out[f"{name}@{step}"] = audio_sensitivity_parts(snapshot.eval())
        out[name] = audio_sensitivity_parts(policy)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a finished PPS or Specialist run directory (Phone)")
    p.add_argument("--steps", default="", help="comma list of snapshot steps to measure as well")
    p.add_argument("--base", default=None, help="base checkpoint or ws:// address (default: the shipped base)")
    args = p.parse_args(argv)
    try:
        steps = [int(s) for s in args.steps.split(",") if s.strip()]
    except ValueError:
        p.error(f"--steps: expected a comma list of integers, got {args.steps!r}")
    try:
        run_method(args.run)
    except ValueError as exc:
        p.error(str(exc))
    from ppsmm.bases import make_base

    print(json.dumps(measure(args.run, steps, make_base(args.base)), indent=1))


if __name__ == "__main__":
    main()
