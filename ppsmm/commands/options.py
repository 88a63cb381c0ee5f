"""Options several commands share."""
from __future__ import annotations

import argparse
from pathlib import Path

from ppsmm.precision import DEFAULT_PRECISION, DEVICE_CHOICES, PRECISIONS


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """`--device cpu|cuda[:N]|auto`, resolved by `ppsmm.precision.resolve_device` (cpu by default: the
    CPU-first default of docs/design.md; auto takes a GPU when one is visible)."""
    parser.add_argument("--device", default="cpu", metavar="|".join(DEVICE_CHOICES),
                        help="where the networks run: cpu, cuda[:N] or auto (cuda if available, else cpu)")


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """`--precision fp32|bf16|auto` (`ppsmm.precision.resolve_precision`): one policy for every command, the base
    and the method's networks alike, recorded in every run and evaluation key. fp32 by default: the same floats on
    every CPU of a kind and for a served and a local base."""
    parser.add_argument("--precision", default=DEFAULT_PRECISION, choices=PRECISIONS,
                        help=f"what the networks compute in: fp32, bf16, or auto (bf16 only where the hardware "
                             f"has it natively); default {DEFAULT_PRECISION}, the same results on any CPU")


def add_config_arguments(parser: argparse.ArgumentParser, command: str) -> None:
    """`--config FILE` and `--preset NAME` (`ppsmm.config_files`, read by `ppsmm.cli` before the flags)."""
    from ppsmm.config_files import PRESETS

    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="options and config sections from a JSON or YAML file; the command line wins")
    parser.add_argument("--preset", default=None, choices=sorted(PRESETS[command]),
                        help="a named set of options: paper (the paper's budget), demo, smoke (seconds, "
                             "measures nothing); a --config file and the command line win")


def add_log_argument(parser: argparse.ArgumentParser, run: str = "RUN") -> None:
    """`--log none|tensorboard` (`ppsmm.curves`): where a run's training curves go besides each stage's
    `losses.jsonl`; `run` names the run folders of the command in its help. Not part of any key: the same run
    with and without it is the same run."""
    from ppsmm.curves import CURVE_LOGS

    parser.add_argument("--log", default="none", choices=CURVE_LOGS,
                        help=f"training curves besides each stage's losses.jsonl: none, or tensorboard (event files "
                             f"under {run}/tensorboard/<stage>/; `tensorboard --logdir {run}/tensorboard`)")


BASE_HELP = ("base: a checkpoint folder, ws://HOST:PORT (a base served by `ppsmm serve-base`) or lerobot:PATH (a "
             "lerobot flow-matching VLA); default: the shipped base")


def add_base_argument(parser: argparse.ArgumentParser, extra: str = "") -> None:
    """`--base SPEC` (`ppsmm.bases.make_base`), with every kind of base named in its help, and
    `--allow-sighted-base`."""
    parser.add_argument("--base", default=None, help=BASE_HELP + extra)
    add_allow_sighted_argument(parser)


def add_allow_sighted_argument(parser: argparse.ArgumentParser) -> None:
    """`--allow-sighted-base`: `make_base(..., allow_sighted_base=True)`; the run and evaluation keys then name what
    the base sees (`ppsmm.provenance.sighted_base`)."""
    parser.add_argument("--allow-sighted-base", action="store_true",
                        help="use a base that reads a sensor beyond cameras and robot state (e.g. a lerobot policy "
                             "with observation.audio.mics among its inputs), refused by default; the run and "
                             "evaluation keys record what it reads")


def check_schedule(spec: str) -> str:
    """`--steering-schedule SPEC` checked (`ppsmm.steering.parse_schedule`): `spec`, or a CommandError naming the
    flag and what is wrong."""
    from ppsmm.commands.errors import CommandError
    from ppsmm.steering import parse_schedule

    try:
        parse_schedule(spec)
    except (ValueError, KeyError) as err:
        raise CommandError(f"--steering-schedule: {str(err).strip(chr(39))}") from err
    return spec
