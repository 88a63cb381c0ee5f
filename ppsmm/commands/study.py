"""`ppsmm study NAME [flags]`: run a registered study (`ppsmm.studies`) with its own flags."""
from __future__ import annotations

import argparse

from ppsmm.registry import STUDIES


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("name", help="a registered study (see `ppsmm studies`)")
    parser.add_argument("study_args", nargs=argparse.REMAINDER, metavar="...",
                        help="the study's own flags (`ppsmm study NAME --help` lists them)")


def run(args: argparse.Namespace) -> int:
    study = STUDIES.get(args.name)  # an unknown name lists the close matches
    return study.run(args.name, list(args.study_args))
