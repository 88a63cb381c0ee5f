"""Options several commands share."""
from __future__ import annotations

import argparse

from ppsmm.precision import DEVICE_CHOICES


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    """`--device cpu|cuda[:N]|auto`, resolved by `ppsmm.precision.resolve_device` (cpu by default: the
    CPU-first default of DESIGN.md; auto takes a GPU when one is visible)."""
    parser.add_argument("--device", default="cpu", metavar="|".join(DEVICE_CHOICES),
                        help="where the networks run: cpu, cuda[:N] or auto (cuda if available, else cpu)")
