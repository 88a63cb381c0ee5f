"""`ppsmm train --task T --method M --data DIR --out RUN`: train a method's stages (resumable).

Data-parallel: `torchrun --nproc_per_node N -m ppsmm.commands.train --task T ...` (or `ppsmm train --ddp ...` under
torchrun) trains on N ranks with the same global batch (`ppsmm.distributed`); rank 0 writes the run."""
from __future__ import annotations

import argparse
import contextlib

import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from ppsmm import distributed, overrides
from ppsmm.output_lock import output_lock
from ppsmm.augment import DEFAULT_AUGMENTATION
from ppsmm.bases import make_base
from ppsmm.curves import check_log
from ppsmm.commands.errors import CommandError
from ppsmm.data import load_dataset
from ppsmm.methods import Method, RunContext, train_run
from ppsmm.methods.context import DEFAULT_PROXY
from ppsmm.commands.options import (add_base_argument, add_config_arguments, add_device_argument, add_log_argument,
                                    add_precision_argument)
from ppsmm.precision import resolve_device, resolve_precision
from ppsmm.registry import METHODS, TASKS
from ppsmm.specs import SpecError
from ppsmm.machine import available_memory
from ppsmm.training import MAX_SEED, TrainConfig, check_batch_fits
from ppsmm.versioning import commit_at_start


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--task", required=True, help="registered task name (see `ppsmm tasks`)")
    parser.add_argument("--method", required=True, help="method name (see `ppsmm methods`)")
    parser.add_argument("--data", required=True, type=Path, help="dataset written by `ppsmm collect`")
    parser.add_argument("--out", required=True, type=Path, help="run directory (resumed if it exists)")
    parser.add_argument("--restart", action="store_true", help="discard an earlier run in --out and train anew")
    add_base_argument(parser)
    parser.add_argument("--steps", type=int, default=None,
                        help=f"gradient steps per stage, >= 1 (default {TrainConfig.steps})")
    parser.add_argument("--seed", type=int, default=0, help="seeds weights, batches and augmentation")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="config override, e.g. proxy.encoders.pointcloud=my_sensor, train.lr=1e-3, "
                             "augment.enabled=true, or the method's own (e.g. pps.distill.rollouts=4, lora-mm.rank=8)")
    add_device_argument(parser)
    add_precision_argument(parser)
    add_log_argument(parser)
    add_config_arguments(parser, "train")
    parser.add_argument("--ddp", action="store_true",
                        help="join the data-parallel process group torchrun set up (automatic under torchrun)")



def _configs(args: argparse.Namespace, device: torch.device | str = "cpu") -> dict:
    """The train and proxy configs from the arguments, every value checked (nothing is read or written yet)."""
    TASKS.get(args.task)  # an unknown task fails here, with suggestions
    method = METHODS.get(args.method)
    check_log(args.log)  # a missing tensorboard package fails here, not after the first stage
    if args.steps is not None and args.steps < 1:
        raise CommandError(f"--steps: expected an integer >= 1, got {args.steps}")
    if not 0 <= args.seed <= MAX_SEED:
        raise CommandError(f"--seed: expected an integer from 0 to {MAX_SEED}, got {args.seed}")
    bf16 = resolve_precision(getattr(args, "precision", None), device)  # `train.bf16` may still override it
    train_cfg = TrainConfig(seed=args.seed, bf16=bf16, **({"steps": args.steps} if args.steps is not None else {}))
    # The method's own config is the section named after it: `--set pps.distill.rollouts=4`.
    return overrides.apply_all({"proxy": DEFAULT_PROXY, "train": train_cfg, "augment": DEFAULT_AUGMENTATION,
                                args.method: method.Config()},
                               overrides.parse_sets(args.sets))


def build_context(args: argparse.Namespace, world: distributed.World | None = None) -> tuple[RunContext, Method]:
    """The run context of the arguments, the base and the proxies on `--device` (under torchrun: the rank's), and
    the method with its config."""
    device = resolve_device(args.device) if world is None else world.device  # fails before anything is loaded
    sections = _configs(args, device)
    data = load_dataset(args.data)
    if data.meta.get("task") not in (None, args.task):
        raise SpecError(f"--data {args.data}: collected for task {data.meta['task']!r}, got --task {args.task!r}")
    proxy = sections["proxy"].check()  # before anything is written
    if proxy.keys is not None:
        data.require_keys(proxy.keys)
    frame_bytes = sum(4 * int(np.prod(spec.shape)) for spec in data.sensor_specs.values())
    check_batch_fits(sections["train"].batch_size, frame_bytes, available_memory())
    base = make_base(args.base, getattr(args, "precision", None) or "fp32", device,  # placed on device if movable
                     allow_sighted_base=getattr(args, "allow_sighted_base", False))
    ctx = RunContext(task=args.task, data=data, base=base, run_dir=args.out, train=sections["train"], proxy=proxy,
                     augment=sections["augment"], device=device, log=args.log)
    return ctx, METHODS.get(args.method)(sections[args.method])


def command_line() -> str:
    """The command as a user would type it: `ppsmm train ...`, also under torchrun (whose argv lacks `train`)."""
    args = sys.argv[1:]
    return shlex.join(["ppsmm", *([] if args[:1] == ["train"] else ["train"]), *args])


def run(args: argparse.Namespace) -> int:
    if not (args.ddp or distributed.launched_by_torchrun()):
        with output_lock(args.out):
            return _train(args, None)
    if args.restart:  # every rank would delete the run directory the others are reading
        raise CommandError("--restart: expected a single-process run, got --ddp; delete --out instead")
    world = distributed.init(args.device)
    try:
        with output_lock(args.out) if world.is_writer else contextlib.nullcontext():  # rank 0 writes the run
            return _train(args, world)
    finally:
        distributed.shutdown()


def _train(args: argparse.Namespace, world: distributed.World | None) -> int:
    ctx, method = build_context(args, world)
    record = {"instruction": ctx.data.instruction, "data": str(args.data), "base": getattr(ctx.base, "source", None),
              "overrides": overrides.parse_sets(args.sets), "command": command_line(),
              "commit": commit_at_start()}
    if world is not None:
        record["ranks"] = world.size
    train_run(args.method, ctx, record, restart=args.restart, method=method)
    info = json.loads((args.out / "run.json").read_text())
    if world is None or world.is_writer:
        ranks = f" on {world.size} ranks" if world is not None else ""
        print(f"trained {args.method} on {args.task}{ranks} in {info['train_seconds']:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":  # `torchrun ... -m ppsmm.commands.train --task T ...`
    from ppsmm.cli import main

    sys.exit(main(["train", *sys.argv[1:]]))
