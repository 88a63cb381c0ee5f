"""`ppsmm convert`: rewrite a dataset of the previous layout with lerobot's feature names (`ppsmm.dataset_layout`).

The work is `ppsmm.data.convert_dataset`; this module parses the arguments and prints what was done.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ppsmm.data import SIDECAR_VERSION, convert_dataset, read_sidecar


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--data", required=True, type=Path, metavar="DIR",
                        help="dataset directory written by `ppsmm collect` (any layout)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="write the converted dataset to this new directory and keep --data as it is "
                             "(default: replace --data in place, once the new one is complete)")


def run(args: argparse.Namespace) -> int:
    version = read_sidecar(args.data)["version"]
    if version == SIDECAR_VERSION and args.out is None:
        print(f"{args.data} already uses the current layout ({SIDECAR_VERSION}); nothing to do")
        return 0
    written = convert_dataset(args.data, args.out)
    print(f"converted {args.data} from layout {version} to layout {SIDECAR_VERSION}: {written}")
    # The data fingerprint covers the sidecar, so a run keyed to the old copy does not resume on the new one.
    print("note: runs trained on the old copy record its fingerprint; resume them on the old copy")
    return 0
