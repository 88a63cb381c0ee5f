"""Score a shipped height-map backbone (with its detector head) on the held-out suite frames of a pretraining run.

    python results/cloud-backbone/held_out_compare.py --run RUN --backbone suite-bev [--out FILE]

RUN is a finished `python -m ppsmm.cloud_pretraining --encoder pointcloud-bev` folder: its held-out layouts (the last
tenth of each task's) are scored with `ppsmm.cloud_pretraining.held_out`, once with the shipped backbone's weights
and once with the run's own, so that two backbones are compared on the same frames.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors.torch import load_file

from ppsmm import cloud_pretraining as cp
from ppsmm.backbones import load_backbone


def shipped_localiser(name: str) -> cp.CloudLocaliser:
    """The localiser with a shipped backbone: camera `front` is the conv backbone, `front-detector` the 1x1 head."""
    model = cp.CloudLocaliser("pointcloud-bev")
    model.encoder.backbone.load_state_dict(load_backbone(f"{name}/{cp.CAMERA}"))
    model.maps.load_state_dict(load_backbone(f"{name}/{cp.CAMERA}{cp.DETECTOR_SUFFIX}"))
    return model


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--backbone", default="suite-bev")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    info = json.loads((args.run / "pretrain.json").read_text())
    _, test = cp.split(cp.collect(args.run, info["layouts_per_task"], info["frames_per_layout"]), info["layouts_per_task"])
    own = cp.CloudLocaliser("pointcloud-bev")
    own.load_state_dict(load_file(str(args.run / "model.safetensors")))
    result = {"run": args.run.name, "run_commit": info["commit"], "held_out_frames": len(test),
              args.backbone: cp.held_out(shipped_localiser(args.backbone), test), "run's own": cp.held_out(own, test)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
