"""`ppsmm train --task T --method M --data DIR --out RUN`: train a method's stages (resumable)."""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from ppsmm import overrides
from ppsmm.augment import DEFAULT_AUGMENTATION
from ppsmm.bases import make_base
from ppsmm.cli import CommandError
from ppsmm.data import load_dataset
from ppsmm.methods import RunContext, train_run
from ppsmm.methods.shared import DEFAULT_PROXY
from ppsmm.registry import METHODS, TASKS
from ppsmm.specs import SpecError
from ppsmm.training import MAX_SEED, DistillConfig, TrainConfig
from ppsmm.versioning import git_commit


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--task", required=True, help="registered task name (see `ppsmm tasks`)")
    parser.add_argument("--method", required=True, help="method name (see `ppsmm methods`)")
    parser.add_argument("--data", required=True, type=Path, help="dataset written by `ppsmm collect`")
    parser.add_argument("--out", required=True, type=Path, help="run directory (resumed if it exists)")
    parser.add_argument("--restart", action="store_true", help="discard an earlier run in --out and train anew")
    parser.add_argument("--base", default=None, help="base: checkpoint folder or ws://HOST:PORT (default: shipped)")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"gradient steps per stage, >= 1 (default {TrainConfig.steps})")
    parser.add_argument("--seed", type=int, default=0, help="seeds weights, batches and augmentation")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="config override, e.g. proxy.encoders.pointcloud=my_sensor, train.lr=1e-3, "
                             "augment.enabled=true")


def _configs(args: argparse.Namespace) -> dict:
    """The train and proxy configs from the arguments, every value checked (nothing is read or written yet)."""
    TASKS.get(args.task)  # an unknown task fails here, with suggestions
    METHODS.get(args.method)
    if args.steps is not None and args.steps < 1:
        raise CommandError(f"--steps: expected an integer >= 1, got {args.steps}")
    if not 0 <= args.seed <= MAX_SEED:
        raise CommandError(f"--seed: expected an integer from 0 to {MAX_SEED}, got {args.seed}")
    train_cfg = TrainConfig(seed=args.seed, **({"steps": args.steps} if args.steps is not None else {}))
    return overrides.apply_all({"proxy": DEFAULT_PROXY, "train": train_cfg, "augment": DEFAULT_AUGMENTATION,
                                "distill": DistillConfig()},
                               overrides.parse_sets(args.sets))


def build_context(args: argparse.Namespace) -> RunContext:
    sections = _configs(args)
    data = load_dataset(args.data)
    if data.meta.get("task") not in (None, args.task):
        raise SpecError(f"--data {args.data}: collected for task {data.meta['task']!r}, got --task {args.task!r}")
    proxy = sections["proxy"]
    if proxy.keys is not None:
        data.require_keys(proxy.keys)
    return RunContext(task=args.task, data=data, base=make_base(args.base), run_dir=args.out,
                      train=sections["train"], proxy=proxy, augment=sections["augment"], distill=sections["distill"])


def run(args: argparse.Namespace) -> int:
    ctx = build_context(args)
    record = {"instruction": ctx.data.instruction, "data": str(args.data), "base": getattr(ctx.base, "source", None),
              "overrides": overrides.parse_sets(args.sets), "command": shlex.join(["ppsmm", *sys.argv[1:]]),
              "commit": git_commit()}
    train_run(args.method, ctx, record, restart=args.restart)
    info = json.loads((args.out / "run.json").read_text())
    print(f"trained {args.method} on {args.task} in {info['train_seconds']:.0f} s -> {args.out}")
    return 0
