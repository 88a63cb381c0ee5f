"""Velocity alignment of a trained PPS run on held-out frames: how well the reference matches the base, and how far
the task proxy departs from both, along the steered denoising path (the bench's alignment study for one run).

The frames come from expert episodes no method trained on (collect them with seeds apart from the demos', e.g.
`ppsmm collect --task phone --episodes 4 --seed 200000 --out held-out`); cosines on training frames would reward a
reference that memorised its distillation set.

    python -m ppsmm.diagnostics.alignment --run RUN --held-out DIR --frames 32 --out alignment.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ppsmm.bases import make_base
from ppsmm.bases.interface import BasePolicy
from ppsmm.measure import alignment, frame_sample, steered_path
from ppsmm.checkpoint import read_json, write_json
from ppsmm.data import load_dataset
from ppsmm.registry import METHODS
from ppsmm.steering import DEFAULT_STEERING_STRENGTH
from ppsmm.versioning import commit_at_start


def run_alignment(run_dir: Path, held_out: Path, base: BasePolicy, frames: int = 32,
                  gamma: float = DEFAULT_STEERING_STRENGTH) -> dict:
    """`{"frames", "held_out_seeds", "gamma", "cosine": {pair: {"mean", "per_step"}}}` for the run's velocity
    fields (its method's `load_velocity_fields`) on `frames` frames of the dataset `held_out`."""
    info = read_json(Path(run_dir) / "run.json")
    method = METHODS.get(info["method"])()
    if not method.velocity_fields:
        raise ValueError(f"--run {run_dir}: method {info['method']!r} has no velocity fields to align "
                         f"(expected a PPS-family run)")
    data = load_dataset(held_out)
    if data.meta.get("task") not in (None, info.get("task")):
        raise ValueError(f"--held-out {held_out}: collected for task {data.meta['task']!r}, the run is "
                         f"{info.get('task')!r}'s")
    idx = frame_sample(data, frames)
    obs = data.observation(idx)
    fields = method.load_velocity_fields(Path(run_dir), base, info["instruction"], obs)
    with torch.no_grad():
        path = steered_path(base, info["instruction"], fields, obs, gamma)
    return {"frames": idx.tolist(), "held_out_seeds": data.meta.get("attempted_seeds"), "gamma": gamma,
            "cosine": alignment(path)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, type=Path, help="a trained PPS run (`ppsmm train --method pps`)")
    parser.add_argument("--held-out", required=True, type=Path, help="dataset of episodes the run never trained on")
    parser.add_argument("--frames", type=int, default=32, help="frames drawn from it (fixed seed)")
    parser.add_argument("--gamma", type=float, default=DEFAULT_STEERING_STRENGTH, help="steering strength")
    parser.add_argument("--base", default=None, help="base (default: the shipped one)")
    parser.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error(f"--frames: expected an integer >= 1, got {args.frames}")
    torch.set_num_threads(1)
    result = run_alignment(args.run, args.held_out, make_base(args.base), args.frames, args.gamma)
    result.update(run=str(args.run), commit=commit_at_start())
    for pair, value in result["cosine"].items():
        print(f"{pair}: {value['mean']:.3f}")
    if args.out is not None:
        write_json(args.out, result)
    else:
        print(json.dumps(result["cosine"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
