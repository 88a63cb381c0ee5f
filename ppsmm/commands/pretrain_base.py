"""`ppsmm pretrain-base --out DIR`: collect the pretraining suite, train the base (resumable), export it."""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
from pathlib import Path

import torch

from ppsmm.checkpoint import CheckpointError, read_json, write_json
from ppsmm.models.flow_policy import PolicyConfig
from ppsmm.policy_io import save_policy
from ppsmm.registry import SUITES, TASKS
from ppsmm.base_pretraining import BASE_POLICY, base_config, collect_suite, load_suite, train_base
from ppsmm.training import TrainConfig
from ppsmm.versioning import commit_at_start



def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--out", required=True, type=Path, help="work directory (data/, train/, model/)")
    parser.add_argument("--episodes-per-task", type=int, default=400, help="scripted demos per suite task")
    parser.add_argument("--steps", type=int, default=12_000, help="gradient steps of the base")
    parser.add_argument("--batch-size", type=int, default=64, help="batch size")
    parser.add_argument("--lr", type=float, default=3e-4, help="peak AdamW learning rate (warm-up, cosine decay)")
    parser.add_argument("--workers", type=int, default=2, help="parallel collection processes")
    parser.add_argument("--suite", default="pretrain", help="registered suite of tasks to pretrain on")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks instead of the suite's")
    parser.add_argument("--width", type=int, default=BASE_POLICY.token_dim,
                        help="token and action-expert width (a multiple of the 8 heads)")
    parser.add_argument("--depth", type=int, default=BASE_POLICY.expert.depth, help="action-expert layers")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                        help="torch threads for training (default: every core; 1 beside other runs)")
    parser.add_argument("--eval-episodes", type=int, default=0,
                        help="then evaluate the base on every suite task, Marble and Phone and write MODEL_CARD.md")


def run(args: argparse.Namespace) -> int:
    if args.threads < 1:
        raise ValueError(f"--threads: expected at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    names = args.tasks.split(",") if args.tasks else list(SUITES.get(args.suite))
    for n in names:
        TASKS.get(n)
    config = base_config(args.width, args.depth)  # checked before any collection starts
    card = args.out / "model" / "pretrain.json"
    if card.exists() and read_json(card)["steps"] == args.steps and _same_architecture(args.out, config):
        # Already trained and exported: skip decoding the suite's frames (about 10 min for 8 x 400 episodes).
        meta = read_json(card)
    else:
        meta = _train_and_export(args, names, config)
    if args.eval_episodes:
        from ppsmm.model_card import evaluate_base, measure_latency, write_card
        results = evaluate_base(args.out / "model", names + ["marble", "phone"], args.eval_episodes)
        print(f"model card: {write_card(args.out / 'model', results, measure_latency(args.out / 'model'))}")
    print(f"base exported to {args.out / 'model'} ({meta['parameters'] / 1e6:.2f}M parameters, "
          f"{meta['train_seconds'] / 60:.1f} min of training)")
    return 0


def _same_architecture(work: Path, config: PolicyConfig) -> bool:
    """Whether the exported base was built with `config` (compared in the JSON form `config.json` keeps)."""
    return read_json(work / "model" / "config.json")["policy"] == json.loads(json.dumps(config.to_dict()))


def _train_and_export(args: argparse.Namespace, names: list[str], config: PolicyConfig) -> dict:
    """Collect the suite (skipping finished tasks), train (resuming), export in bf16; returns pretrain.json."""
    collect_suite(args.out / "data", names, args.episodes_per_task, args.workers)
    suite = load_suite(args.out / "data", names)
    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup=500, checkpoint_every=200)
    try:
        policy, normalizer, progress = train_base(suite, args.out / "train", cfg, config)
    except CheckpointError as err:
        raise CheckpointError(f"{err}\n  {args.out / 'train'} holds a run of another --width/--depth; "
                              "use another --out, or delete train/ to start over") from err
    meta = {"command": shlex.join(["ppsmm", *sys.argv[1:]]), "commit": commit_at_start(), "tasks": names,
            "episodes_per_task": args.episodes_per_task, "frames": suite.num_frames, "steps": cfg.steps,
            "batch_size": cfg.batch_size, "train_seconds": progress["seconds"], "final_loss": progress["final_loss"],
            "parameters": sum(p.numel() for p in policy.parameters())}
    shutil.rmtree(args.out / "model" / "eval", ignore_errors=True)  # evaluations of an older export are stale
    save_policy(args.out / "model", policy, normalizer, meta, dtype=torch.bfloat16)
    write_json(args.out / "model" / "pretrain.json", meta)
    return meta
