"""`ppsmm` command line (docs/design.md section 4). Each subcommand lives in `ppsmm/commands/<name>.py`."""
from __future__ import annotations

import argparse
import difflib
import importlib
import json
import os
import re
import sys
import warnings
import traceback
from pathlib import Path
from typing import NoReturn

from ppsmm.commands.errors import CommandError
from ppsmm.registry import RegistryError
from ppsmm.specs import SpecError
from ppsmm.versioning import commit_at_start

# name -> (module under ppsmm.commands, one-line help). Modules are imported only when their command runs, so
# `ppsmm --help` is fast and the core works where mujoco or lerobot are absent.
COMMANDS: dict[str, tuple[str, str]] = {
    "tasks": ("listing", "list registered tasks with their sensors"),
    "encoders": ("listing", "list registered sensor encoders"),
    "methods": ("listing", "list registered methods"),
    "suites": ("listing", "list registered pretraining suites (ordered task lists)"),
    "studies": ("listing", "list registered studies: diagnostics, micro-benchmarks, figures (`ppsmm study NAME`)"),
    "study": ("study", "run a registered study: `ppsmm study NAME [its flags]`, `ppsmm study NAME --help`"),
    "collect": ("collect", "run a task's scripted expert and write a LeRobotDataset"),
    "convert": ("convert", "rewrite a dataset of the previous layout with lerobot's feature names"),
    "train": ("train", "train a method (PPS, ablations, baselines) on demos; resumable"),
    "eval": ("eval", "evaluate a trained run or the base alone on fixed seeds"),
    "pretrain-base": ("pretrain_base", "pretrain a base like the shipped one: collect the suite, train, export"),
    "make-tiny-vlm": ("make_tiny_vlm", "write a tiny SmolVLM folder (random weights) for offline SmolVLA training"),
    "serve-base": ("serve_base", "serve the frozen base for velocity queries over websockets (loopback)"),
    "bench": ("bench", "the whole comparison on Marble and Phone, resumable; writes REPORT.md and summary.json"),
    "demo": ("demo", "the main job: Phone demos -> PPS proxies -> base vs PPS table, figure and video"),
}


def _quiet_dependencies() -> None:
    # peft 0.22 warns at import that transformers < 5.6 is deprecated; the pinned stack needs transformers 4.57
    # (docs/design.md section 5), so the warning tells a user nothing they can act on.
    warnings.filterwarnings("ignore", category=FutureWarning, module=r"peft(\.|$)")


def _set_threads() -> None:
    # 2-core machines stall ~16 ms in OpenBLAS with its default threading (docs/design.md section 2).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


class _DefaultsFormatter(argparse.HelpFormatter):
    """Help that shows each option's default, unless it has none or the help text already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = action.default not in (None, False, argparse.SUPPRESS, []) and "default" not in text
        return f"{text} (default: %(default)s)".strip() if shown and action.option_strings else text


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and 'did you mean' for a mistyped command."""

    def error(self, message: str) -> "NoReturn":
        # Only the command's own choice is a command: another flag's bad choice keeps argparse's message, which
        # names the flag, the value and the choices.
        match = re.search(r"argument COMMAND: invalid choice: '([^']*)'", message)
        if match:
            close = difflib.get_close_matches(match.group(1), list(COMMANDS), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            message = f"unknown command {match.group(1)!r}{hint} (see 'ppsmm --help')"
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line; `only`: the one command whose options are built (the others are listed by name and help
    alone), so a command imports its own module and not every other's (`ppsmm encoders` imported matplotlib,
    MuJoCo and the websocket server through the demo, the tasks and serve-base: ~0.7 s of its ~3.8 s start)."""
    parser = _Parser(prog="ppsmm", description="Cross-modality Proxy Policy Steering.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_DefaultsFormatter)
        p.add_argument("--plugin", action="append", default=[], metavar="MODULE",
                       help="import a user module (registering encoders/tasks/methods) before anything is built")
        p.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
        if only is None or name == only:
            _module(module).add_arguments(p, name)
    return parser


def _layer_config(parser: argparse.ArgumentParser, argv: list[str]) -> None:
    """`--preset` and `--config FILE` of a configurable command (`ppsmm.config_files`): their options become the
    subcommand's defaults (so flags on the command line still win, and a required flag may come from the file),
    their config sections `--set` items placed before the command line's (which then win)."""
    from ppsmm.config_files import CONFIGURABLE, preset, read_config_file, split_layers

    if not argv or argv[0] not in CONFIGURABLE:
        return
    early = argparse.ArgumentParser(add_help=False)
    early.add_argument("--config", type=Path, default=None)
    early.add_argument("--preset", default=None)
    known, _ = early.parse_known_args(argv[1:])
    layers: dict = {}
    if known.preset is not None:
        layers.update(preset(argv[0], known.preset))
    if known.config is not None:
        layers.update(read_config_file(known.config))
    if not layers:
        return
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[argv[0]]
    actions = {a.dest: a for a in sub._actions if a.option_strings and a.dest not in ("help", "config", "preset")}
    where = f"--config {known.config}" if known.config is not None else f"--preset {known.preset}"
    options, sets = split_layers(layers, actions, where)
    for dest in options:
        actions[dest].required = False  # given by the file; the command line may still override it
    for group in sub._mutually_exclusive_groups:  # e.g. eval's --run | --method, one of them given by the file
        if any(a.dest in options for a in group._group_actions):
            group.required = False
    sub.set_defaults(**options)
    if sets:
        if "sets" not in actions:
            raise ValueError(f"{where}: ppsmm {argv[0]} takes no config sections, got {sorted(sets)}")
        sub.set_defaults(sets=[f"{k}={json.dumps(v)}" for k, v in sets.items()])
        actions["sets"].default = sub.get_default("sets")


def _module(module: str):
    return importlib.import_module(f"ppsmm.commands.{module}")


# Errors a user can cause (a bad argument, file, plugin or configuration): one line and exit code 2, never a
# traceback (unless --debug). Anything else is a bug and keeps its traceback.
USER_ERRORS = (RegistryError, SpecError, CommandError, ValueError, OSError, ImportError)


def main(argv: list[str] | None = None) -> int:
    _set_threads()
    commit_at_start()  # before any result is written: the commit of the code this process loads
    _quiet_dependencies()
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(only=argv[0] if argv and argv[0] in COMMANDS else "")
    try:
        _layer_config(parser, argv)
    except (ValueError, OSError) as err:
        print(f"ppsmm {argv[0]}: error: {err}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from ppsmm.plugins import load_builtins, load_entry_points, load_plugins

    try:
        load_builtins()
        load_entry_points()
        load_plugins(args.plugin)
        return int(_module(COMMANDS[args.command][0]).run(args) or 0)
    except USER_ERRORS as err:
        if args.debug:
            traceback.print_exc()
        print(f"ppsmm {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ppsmm {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
