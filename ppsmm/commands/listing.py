"""`ppsmm tasks | encoders | methods | suites | studies`: list what is registered."""
from __future__ import annotations

import argparse

from ppsmm.registry import ENCODERS, METHODS, STUDIES, SUITES, TASKS

REGISTRIES = {"tasks": TASKS, "encoders": ENCODERS, "methods": METHODS, "suites": SUITES, "studies": STUDIES}


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("pattern", nargs="?", default="*", help="shell-style wildcard filter, e.g. 'pre*'")


def describe(kind: str, name: str) -> str:
    """One line per entry: the name and, where the entry offers one, a short description."""
    entry = REGISTRIES[kind].get(name)
    if isinstance(entry, (tuple, list)):  # a suite: its tasks, in order
        return f"{name:<18} {len(entry)} tasks: {', '.join(entry)}"
    describe_fn = getattr(entry, "describe", None)
    text = describe_fn() if callable(describe_fn) else (entry.__doc__ or "").strip().splitlines()[:1]
    text = text if isinstance(text, str) else (text[0] if text else "")
    return f"{name:<18} {text}".rstrip()


def run(args: argparse.Namespace) -> int:
    names = REGISTRIES[args.command].names(args.pattern)
    if not names:
        print(f"(no {args.command} registered matching {args.pattern!r})")
    for name in names:
        print(describe(args.command, name))
    return 0
