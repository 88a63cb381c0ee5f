"""`ppsmm make-tiny-vlm DIR`: write a tiny SmolVLM folder (config, processor, tokenizer, random weights) for
offline SmolVLA runs: `lerobot-train --policy.type=smolvla --policy.vlm_model_name=DIR` (docs/lerobot.md).

The work is `ppsmm.bases.tiny_vlm.write_tiny_vlm`; this module parses the arguments and prints what was written.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ppsmm.commands.errors import CommandError


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("out", type=Path, metavar="DIR", help="the folder to write (new or empty)")
    parser.add_argument("--force", action="store_true",
                        help="write the files over a folder that is not empty (other files in it are left)")


def run(args: argparse.Namespace) -> int:
    from ppsmm.bases.tiny_vlm import write_tiny_vlm

    try:
        written = write_tiny_vlm(args.out, force=args.force)
    except FileExistsError as err:  # the message names the folder, what it holds and --force
        raise CommandError(str(err)) from None
    print(f"wrote a tiny SmolVLM (random weights) to {args.out}: {', '.join(written)}")
    print(f"use it offline: lerobot-train --policy.type=smolvla --policy.vlm_model_name={args.out} "
          "--policy.resize_imgs_with_padding='[32, 32]' ...")
    return 0
