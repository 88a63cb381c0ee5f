"""Audio sensitivity of a finished Phone PPS run's proxies, at its stage-2 snapshots and at the end.

    python -m ppsmm.diagnostics.sensitivity --run RUN [--steps 1000,5000] [--base PATH]

Prints one JSON object: for the task proxy at each snapshot step and `final`, and for the reference, the
`ppsmm.diagnostics.stage2.audio_sensitivity_parts` (ratio, between-phone and between-noise variances; seeds
2000-2011 x 16 noises), so a budget axis can tell a stronger pull of the ringing phone from a collapsed noise spread.
"""
from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a finished PPS run directory (Phone)")
    p.add_argument("--steps", default="", help="comma list of stage-2 snapshot steps to measure as well")
    p.add_argument("--base", default=None, help="base checkpoint or ws:// address (default: the shipped base)")
    args = p.parse_args(argv)
    try:
        steps = [int(s) for s in args.steps.split(",") if s.strip()]
    except ValueError:
        p.error(f"--steps: expected a comma list of integers, got {args.steps!r}")
    import encoders  # noqa: F401  (registers the built-in encoders)
    from ppsmm.bases import make_base
    from ppsmm.diagnostics.stage2 import audio_sensitivity_parts
    from ppsmm.registry import METHODS
    from ppsmm.training import load_snapshot

    task_proxy, reference = METHODS.get("pps")().proxies(args.run, make_base(args.base))
    out = {"run": str(args.run), "reference": audio_sensitivity_parts(reference.eval())}
    for step in steps:
        snapshot = load_snapshot(copy.deepcopy(task_proxy), args.run / "task", step)
        out[f"task_proxy@{step}"] = audio_sensitivity_parts(snapshot.eval())
    out["task_proxy"] = audio_sensitivity_parts(task_proxy.eval())
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
