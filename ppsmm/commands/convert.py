"""`ppsmm convert`: rewrite a dataset of the previous layout with lerobot's feature names (`ppsmm.dataset_layout`),
or, with `--base-view rgb`, write the copy a base should be trained on (cameras and robot state only).

The work is `ppsmm.data.convert_dataset` / `ppsmm.data.base_view_dataset`; this module parses the arguments and
prints what was done.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ppsmm.commands.errors import CommandError
from ppsmm.data import SIDECAR_VERSION, base_view_dataset, convert_dataset, read_sidecar
from ppsmm.dataset_layout import feature_name
from ppsmm.output_lock import output_lock

BASE_VIEWS = ("rgb",)


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--data", required=True, type=Path, metavar="DIR",
                        help="dataset directory written by `ppsmm collect` (any layout)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="write the converted dataset to this new directory and keep --data as it is "
                             "(default: replace --data in place, once the new one is complete)")
    parser.add_argument("--base-view", default=None, choices=BASE_VIEWS,
                        help="rgb: write to --out the dataset a base should be trained on, the cameras and robot "
                             "state only (audio, point clouds and every other sensor left out)")


def run(args: argparse.Namespace) -> int:
    if args.base_view is not None:
        return _base_view(args)
    version = read_sidecar(args.data)["version"]
    if version == SIDECAR_VERSION and args.out is None:
        print(f"{args.data} already uses the current layout ({SIDECAR_VERSION}); nothing to do")
        return 0
    written = convert_dataset(args.data, args.out)
    print(f"converted {args.data} from layout {version} to layout {SIDECAR_VERSION}: {written}")
    # The data fingerprint covers the sidecar, so a run keyed to the old copy does not resume on the new one.
    print("note: runs trained on the old copy record its fingerprint; resume them on the old copy")
    return 0


def _base_view(args: argparse.Namespace) -> int:
    # Never in place: the sensors left out are the point of the original dataset.
    if args.out is None:
        raise CommandError(f"--base-view {args.base_view}: writes a new dataset beside --data; expected --out DIR, "
                           "got none")
    read_sidecar(args.data)  # a missing or damaged dataset is named before anything is written
    with output_lock(args.out):
        written, dropped = base_view_dataset(args.data, args.out)
    left_out = ", ".join(feature_name(key) for key in dropped) or "nothing (it had no other sensor)"
    print(f"wrote the base's view of {args.data} to {written}: cameras and robot state; left out {left_out}")
    return 0
