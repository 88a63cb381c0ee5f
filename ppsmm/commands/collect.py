"""`ppsmm collect`: run a task's scripted expert and write the demos as a LeRobotDataset (docs/design.md sec. 4).

The work is `ppsmm.collection.collect`; this module parses the arguments and prints the expert success rate.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ppsmm.output_lock import output_lock
from ppsmm.collection import collect
from ppsmm.overrides import parse_sets


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--task", required=True, help="registered task name (see `ppsmm tasks`)")
    parser.add_argument("--episodes", required=True, type=int, metavar="N", help="episodes to store")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="dataset directory to create")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first seed; episode i uses S+i")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="task option, value parsed as JSON when possible (e.g. --set num_marbles=2)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a dataset ppsmm wrote at --out (any other directory is refused)")
    parser.add_argument("--keep-failures", action="store_true",
                        help="store seeds S..S+N-1 whatever their outcome (default: only successes)")
    parser.add_argument("--max-attempts", type=int, default=None, metavar="M",
                        help="give up after M seeds when collecting successes (default 3N)")


def command_line(args: argparse.Namespace) -> str:
    """The canonical command that reproduces this dataset (stored in its sidecar)."""
    parts = ["ppsmm", "collect", "--task", args.task, "--episodes", str(args.episodes), "--out", str(args.out),
             "--seed", str(args.seed)]
    for item in args.overrides:
        parts += ["--set", item]
    if args.keep_failures:
        parts.append("--keep-failures")
    if args.max_attempts is not None:
        parts += ["--max-attempts", str(args.max_attempts)]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    with output_lock(args.out):
        tally = collect(args.task, args.episodes, args.out, args.seed, parse_sets(args.overrides),
                        only_success=not args.keep_failures, max_attempts=args.max_attempts,
                        overwrite=args.overwrite, command=command_line(args))
    stored = len(tally.seeds) if args.keep_failures else sum(tally.successes)
    print(f"{tally.line()} (seeds {tally.seeds[0]}..{tally.seeds[-1]})")
    print(f"wrote {stored} episodes to {args.out}")
    if stored < args.episodes:
        print(f"warning: only {stored} of {args.episodes} episodes succeeded within {len(tally.seeds)} attempts; "
              "raise --max-attempts or check the expert", file=sys.stderr)
        return 1
    return 0
