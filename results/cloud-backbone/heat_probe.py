"""Read Marble's marbles off a pretrained backbone's own heat-map head (no fitting on Marble at all): the two
highest peaks of the map (`encoders.pointcloud_peaks.find_peaks`: 3 x 3 non-maximum suppression, refined by the
probability-weighted centre of the peak's 3 x 3 window), matched to the two marbles; error per marble in cm on
the validation layouts' first frames.

    python results/cloud-backbone/heat_probe.py --run RUN --encoder pointcloud-bev --seeds 3000:3100

With `--tokens BACKBONE` it reads instead the positions the `pointcloud-peaks` encoder puts into its first two
object tokens (its detector and refinement, the shipped backbone `BACKBONE`, e.g. suite-bev/front).
"""
from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from encoders.pointcloud_peaks import find_peaks
from ppsmm import cloud_pretraining as cp
from ppsmm.registry import ENCODERS, TASKS


def matched_errors(pred: np.ndarray, true: np.ndarray) -> list[float]:
    best = min(itertools.permutations(range(len(true))),
               key=lambda p: sum(np.linalg.norm(pred[i] - true[j]) for i, j in enumerate(p)))
    return [float(np.linalg.norm(pred[i] - true[j]) * 100) for i, j in enumerate(best)]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, default=None, help="a finished `ppsmm.cloud_pretraining --out RUN` folder")
    p.add_argument("--encoder", default="pointcloud-bev")
    p.add_argument("--seeds", default="3000:3100")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--tokens", metavar="BACKBONE", default=None)
    args = p.parse_args()
    start, stop = (int(v) for v in args.seeds.split(":"))
    if args.tokens:
        tokens = ENCODERS.get("pointcloud-peaks")((cp.NUM_POINTS, 3), backbone=args.tokens, freeze_backbone=True).eval()
    else:
        model = cp.CloudLocaliser(args.encoder)
        model.load_state_dict(load_file(str(args.run / "model.safetensors")))
        model.eval()
    cells = cp.cell_centres()
    errors = []
    for obs, marbles in TASKS.get("marble").first_layouts(list(range(start, stop))):
        cloud = torch.from_numpy(obs["pointcloud/front"])[None]
        with torch.no_grad():
            if args.tokens:
                found = tokens.detections(tokens.backbone_features(cloud))[1][0, : len(marbles)].numpy()
            else:
                prob = model(cloud)[0].sigmoid().view(1, 1, cp.GRID, cp.GRID)
                found = find_peaks(prob, cells, len(marbles))[1][0].numpy()
        errors += matched_errors(found, marbles)
    e = np.array(errors)
    result = {"run": args.tokens or args.run.name, "encoder": "pointcloud-peaks" if args.tokens else args.encoder,
              "seeds": args.seeds, "marbles": len(e),
              "mean_cm": round(float(e.mean()), 2), "median_cm": round(float(np.median(e)), 2),
              "within_radius": round(float((e < 1.5).mean()), 3), "within_2r": round(float((e < 3.0).mean()), 3)}
    print(json.dumps(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
