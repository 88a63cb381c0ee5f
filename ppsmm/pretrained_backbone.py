"""Export the RGB backbones of a policy trained on the pretraining suite as a shipped proxy backbone.

The PPS authors start their proxies from a pretrained visual encoder (DINOv3); nothing can be downloaded here, so
ppsmm pretrains its own: a proxy-sized policy (width 128, 3 expert layers) trained by `ppsmm pretrain-base` on the
suite's demos, never from the shipped base's weights (PPS must not need them). This module takes that policy's
per-camera conv backbones into `ppsmm/assets/backbones/NAME/` (safetensors + config.json + MODEL_CARD.md):

    ppsmm pretrain-base --out runs/rgb-backbone --episodes-per-task 100 --steps 5000 --width 128 --depth 3 \\
        --eval-episodes 0
    python -m ppsmm.pretrained_backbone --run runs/rgb-backbone --name suite
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch

from ppsmm.backbones import BACKBONE_DIR
from ppsmm.checkpoint import read_json, write_json
from ppsmm.versioning import commit_at_start

ENCODER_PREFIX = "obs_encoder.encoders."
BACKBONE_PART = ".backbone."


def backbone_tensors(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """`{CAMERA.<backbone key>: tensor}` for every `rgb/CAMERA` encoder backbone in a policy state dict."""
    out = {}
    for name, tensor in state.items():
        if not name.startswith(ENCODER_PREFIX + "rgb/") or BACKBONE_PART not in name:
            continue
        key, rest = name[len(ENCODER_PREFIX):].split(BACKBONE_PART, 1)
        out[f"{key.split('/', 1)[1]}.{rest}"] = tensor.detach().float().contiguous()
    if not out:
        raise ValueError(f"expected rgb/CAMERA encoder backbones ({ENCODER_PREFIX}rgb/...{BACKBONE_PART}...), "
                         "found none")
    return out


def _portable(command: str) -> str:
    """The pretraining command with its work directory written as RUN (where it ran is nobody's business)."""
    words = command.split()
    return " ".join("RUN" if i and words[i - 1] == "--out" else w for i, w in enumerate(words))


def card_text(name: str, info: dict) -> str:
    cams = ", ".join(info["cameras"])
    return f"""# Proxy RGB backbone `{name}`

Conv backbones (4 conv + GroupNorm layers, 64x64 RGB -> 128 x 8 x 8 features, {info['parameters_per_camera']:,}
parameters per camera; cameras: {cams}) for ppsmm's proxies, selected with
`--set proxy.encoder_kwargs.rgb/front.backbone={name}/front` (and `rgb/wrist`), frozen with
`--set proxy.encoder_kwargs.rgb.freeze_backbone=true`.

- **Data**: scripted demos of the pretraining suite ({info['episodes_per_task']} per task, tasks
  {', '.join(info['tasks'])}; {info['frames']:,} frames). No Marble or Phone demos, no evaluation seeds.
- **Objective**: flow-matching behaviour cloning of a proxy-sized, instruction-conditioned policy (token width
  {info['width']}, {info['depth']} expert layers) — the backbones are its RGB encoders. Not distilled from the shipped
  base and not initialised from it.
- **Training**: {info['steps']} steps of batch {info['batch_size']}, final loss {info['final_loss']:.3f},
  {info['train_seconds'] / 60:.0f} min on one CPU thread.
- **Made by** (commit `{info['commit']}`):

      {info['command']}
      python -m ppsmm.pretrained_backbone --run RUN --name {name}
"""


def export(run: Path, out_dir: Path, name: str) -> dict:
    """Write `out_dir/{model.safetensors, config.json, MODEL_CARD.md}` from the `pretrain-base` run `run`."""
    from safetensors.torch import load_file, save_file

    model = run / "model"
    info = read_json(model / "pretrain.json")  # written by `ppsmm pretrain-base` with the exported policy
    tensors = backbone_tensors(load_file(str(model / "model.safetensors")))
    cameras = sorted({k.split(".", 1)[0] for k in tensors})
    config = read_json(model / "config.json")
    policy = config.get("policy", config)
    summary = {
        "name": name, "cameras": cameras, "source": "ppsmm pretrain-base (suite demos)", "commit": commit_at_start(),
        "parameters_per_camera": sum(t.numel() for k, t in tensors.items() if k.startswith(cameras[0] + ".")),
        "tasks": list(info["tasks"]), "episodes_per_task": info["episodes_per_task"], "frames": info["frames"],
        "steps": info["steps"], "batch_size": info["batch_size"], "final_loss": info["final_loss"],
        "train_seconds": info["train_seconds"], "command": _portable(info["command"]),
        "width": policy.get("token_dim"), "depth": policy.get("expert", {}).get("depth"),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".model.{os.getpid()}.tmp"
    save_file(tensors, str(tmp), metadata={"name": name, "cameras": json.dumps(cameras)})
    os.replace(tmp, out_dir / "model.safetensors")
    write_json(out_dir / "config.json", summary)
    (out_dir / "MODEL_CARD.md").write_text(card_text(name, summary))
    return summary


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a finished `ppsmm pretrain-base --out RUN` folder")
    p.add_argument("--name", default="suite", help="backbone name (default: suite)")
    p.add_argument("--out", type=Path, default=None, help="destination (default: the shipped backbones folder)")
    args = p.parse_args(argv)
    print(json.dumps(export(args.run, args.out or BACKBONE_DIR / args.name, args.name), indent=1))


if __name__ == "__main__":
    main()
