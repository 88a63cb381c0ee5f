"""Pretrain the point-cloud encoder's per-point MLP on suite layouts to find objects; ship it as a backbone.

The Marble probe (`results/marble-probe`) found the proxies' PointNet token keeps where the marbles are only in a
form no readout fitted on the 50 demo layouts undoes, while the same readout improves steadily with more layouts:
the encoder lacks data, not capacity. The RGB backbones meet this by pretraining on the suite (`ppsmm.backbones`);
this module does the same for the cloud. Data: front clouds of the pretraining suite's marble and block tasks
(never Marble's own scenes, never a demo, validation or evaluation seed), at the start of each layout and at
random steps of its scripted expert's episode (so marbles in the gripper and in the cup are seen). Target, from
the simulator: a heat map of the marbles' table positions on a grid over the workspace, and the cup's position.
The exported weights are the per-point MLP only (`encoders.pointcloud.PointCloudEncoder.point_mlp`); a proxy
names them `--set proxy.encoder_kwargs.pointcloud/front.backbone=suite-cloud/front`.

    python -m ppsmm.cloud_pretraining --out runs/cloud-backbone --layouts-per-task 800 --steps 3000
    python -m ppsmm.cloud_pretraining --out runs/cloud-backbone --export suite-cloud
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ppsmm.augment import AugmentConfig, augment_pointcloud
from ppsmm.backbones import BACKBONE_DIR, WEIGHTS
from ppsmm.checkpoint import read_json, write_json
from ppsmm.envs import make_task
from ppsmm.registry import ENCODERS, TASKS
from ppsmm.training import TrainConfig, train
from ppsmm.versioning import commit_at_start

# Suite tasks with marbles and a cup (and blocks, so "a small object" is not enough to be a marble).
CLOUD_TASKS = ("pre-marble-cup-red", "pre-marble-lift-purple", "pre-block-cup-yellow")
CLOUD_SEED = 200_000
"""layout seeds: task i uses CLOUD_SEED + 10_000 * i + j; disjoint from demos (0+), evaluation (1000+),
validation (3000+) and the base's suite (100_000+)."""
MAX_MARBLES = 3
NUM_POINTS, CLOUD_SIZE, MIN_HEIGHT = 512, 96, 0.004  # Marble's defaults (`tasks.marble.MarbleConfig`)
GRID = 16
"""heat-map cells per side over the 60 x 50 cm workspace: 3.75 x 3.1 cm cells, about a marble's diameter."""
SIGMA = 0.02
"""width of a marble's bump on the heat map: wide enough that a marble anywhere in a cell lights that cell to at
least 0.47 (the half-diagonal of a cell is 2.4 cm), so neighbouring cells share it and their ratio says where."""
CAMERA = "front"
ARRAYS = ("clouds", "marbles", "marble_mask", "cup", "has_cup", "layout")


@dataclass(frozen=True)
class CloudData:
    """clouds `(M, N, 3)`, marbles `(M, 3, 3)` (padded), marble_mask `(M, 3)`, cup `(M, 3)`, has_cup `(M,)`,
    layout `(M,)`: the frame's layout index within its task."""

    clouds: torch.Tensor
    marbles: torch.Tensor
    marble_mask: torch.Tensor
    cup: torch.Tensor
    has_cup: torch.Tensor
    layout: torch.Tensor

    def __len__(self) -> int:
        return len(self.clouds)

    def subset(self, idx: torch.Tensor) -> "CloudData":
        return CloudData(*(getattr(self, a)[idx] for a in ARRAYS))


def _labels(task) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    marbles = [o.pos(task.data) for n, o in task.objects.items() if task.kinds[n] == "marble"]
    padded = np.zeros((MAX_MARBLES, 3), np.float32)
    mask = np.zeros(MAX_MARBLES, np.float32)
    if marbles:  # the block task has none: an empty heat map
        padded[: len(marbles)], mask[: len(marbles)] = np.stack(marbles), 1.0
    cup = task.cup_center().astype(np.float32) if task.has_cup else np.zeros(3, np.float32)
    return padded, mask, cup, bool(task.has_cup)


def _cloud(task) -> np.ndarray:
    return TASKS.get("marble").front_cloud(task, NUM_POINTS, CLOUD_SIZE, MIN_HEIGHT)


def layout_frames(task, seed: int, frames: int) -> list[tuple]:
    """Up to `frames` (cloud, marbles, mask, cup, has_cup) of one layout: its first state and states at random steps of
    its scripted expert's episode (the episode's own seed picks them)."""
    task.reset(seed=seed)
    rng = np.random.default_rng([seed, 7])
    expert = task.expert(np.random.default_rng([seed, 8]))
    at = {0, *rng.integers(1, task.max_steps, size=frames - 1).tolist()}
    out = []
    for step in range(task.max_steps):
        if step in at:
            out.append((_cloud(task), *_labels(task)))
        _, _, terminated, truncated, _ = task.step(np.asarray(expert.act(task), np.float32), observe=False)
        if terminated or truncated:
            break
    return out


def collect(out: Path, layouts: int, frames: int) -> CloudData:
    """Collect (or read back) every task's frames under `out/data/TASK.safetensors` (one file per task: a killed
    collection redoes only the task it was in)."""
    from safetensors.torch import load_file, save_file
    from tqdm import tqdm

    parts = []
    for i, name in enumerate(CLOUD_TASKS):
        path = out / "data" / f"{name}.safetensors"
        if not path.is_file():
            # The task renders at the cloud's size so that its offscreen buffer holds the depth image (the suite's
            # own 64 px would leave a third of each side of the 96 px depth unread: before the fix, every frame).
            task = make_task(name, image_size=CLOUD_SIZE)
            rows = []
            for j in tqdm(range(layouts), desc=f"clouds {name}", dynamic_ncols=True, leave=False):
                rows += [(*r, j) for r in layout_frames(task, CLOUD_SEED + 10_000 * i + j, frames)]
            task.close()
            tensors = {a: torch.from_numpy(np.stack([np.asarray(r[k]) for r in rows])) for k, a in enumerate(ARRAYS)}
            tensors["has_cup"], tensors["layout"] = tensors["has_cup"].float(), tensors["layout"].long()
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            save_file(tensors, str(tmp))
            os.replace(tmp, path)
        parts.append(load_file(str(path)))
    return CloudData(*(torch.cat([p[a] for p in parts]) for a in ARRAYS))


def cell_centres() -> torch.Tensor:
    """`(GRID * GRID, 2)` table xy of the heat map's cells, row-major over (x, y)."""
    xs, ys = (torch.linspace(lo + (hi - lo) / (2 * GRID), hi - (hi - lo) / (2 * GRID), GRID)
              for lo, hi in TASKS.get("marble").workspace_xy)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)


def heat_map(marbles: torch.Tensor, mask: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """`(B, K, 3)` marble positions, `(B, K)` mask -> `(B, C)` in [0, 1]: each cell the largest Gaussian bump
    (width SIGMA) of a present marble at the cell's centre."""
    d2 = ((cells[None, None] - marbles[:, :, None, :2]) ** 2).sum(-1)  # (B, K, C)
    bumps = torch.exp(-d2 / (2 * SIGMA ** 2)) * mask[:, :, None]
    return bumps.amax(dim=1)


class CloudLocaliser(nn.Module):
    """A point-cloud encoder's backbone with a marble heat-map head `(B, GRID**2)` logits and the cup's xy `(B, 2)`.

    `pointcloud` (the DP3 PointNet): two linear heads on its max-pooled feature. `pointcloud-bev` (the height-map
    conv net): a 1x1 conv on its 16 x 16 feature map (one cell per heat-map cell) gives the marble logits and a cup
    map whose soft arg-max over the cells is the cup's xy."""

    def __init__(self, encoder: str = "pointcloud"):
        super().__init__()
        if encoder not in BACKBONE_PARTS:
            raise ValueError(f"--encoder: expected one of {sorted(BACKBONE_PARTS)}, got {encoder!r}")
        self.kind = encoder
        self.encoder = ENCODERS.get(encoder)((NUM_POINTS, 3))
        if encoder == "pointcloud":
            width = self.encoder.proj[0].in_features  # the pooled feature's
            self.heat, self.cup = nn.Linear(width, GRID * GRID), nn.Linear(width, 2)
        else:
            self.maps = nn.Conv2d(self.encoder.backbone[-3].out_channels, 2, 1)
            self.register_buffer("cells", cell_centres(), persistent=False)

    def forward(self, clouds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.encoder.backbone_features(clouds)  # pooled `(B, 256)` or a map `(B, 64, 16, 16)`
        if self.kind == "pointcloud":
            return self.heat(features), self.cup(features)
        maps = self.maps(features).flatten(2)  # (B, 2, cells): rows x, columns y, as `cell_centres`
        if maps.shape[-1] != GRID * GRID:
            raise ValueError(f"pointcloud-bev: expected a {GRID} x {GRID} feature map, got {maps.shape[-1]} cells")
        return maps[:, 0], maps[:, 1].softmax(-1) @ self.cells


DETECTOR_SUFFIX = "-detector"  # as `encoders.pointcloud_peaks` reads it (the core does not import the encoders)

# The part of each encoder a backbone file holds (`ppsmm.backbones`): what `backbone=NAME/front` loads.
BACKBONE_PARTS = {"pointcloud": "point_mlp", "pointcloud-bev": "backbone"}


def localiser_loss(model: CloudLocaliser, data: CloudData, batch: int):
    """BCE of the heat map (soft targets) + MSE of the cup's xy in cm where there is a cup, on augmented clouds."""
    cells, augment = cell_centres(), AugmentConfig()

    def loss_fn(step: int, g: torch.Generator):
        b = data.subset(torch.randint(0, len(data), (batch,), generator=g))
        logits, cup = model(augment_pointcloud(b.clouds, augment, g))
        heat = nn.functional.binary_cross_entropy_with_logits(logits, heat_map(b.marbles, b.marble_mask, cells))
        cup_err = (((cup - b.cup[:, :2]) * 100) ** 2).sum(-1)
        cup_loss = (cup_err * b.has_cup).sum() / b.has_cup.sum().clamp(min=1)
        return heat + 0.01 * cup_loss, {"heat": heat.item(), "cup_cm": cup_loss.detach().sqrt().item()}

    return loss_fn


@torch.no_grad()
def held_out(model: CloudLocaliser, data: CloudData) -> dict[str, float]:
    """On held-out layouts: heat-map BCE; the cup's error (cm); the share of marbles found (the probability of the
    nearest cell at least half its target); and hot cells (> 0.5) per frame 7.5 cm or more from every marble."""
    model.eval()
    cells = cell_centres()
    logits, cup = model(data.clouds)
    hot = logits.sigmoid() > 0.5  # (M, C)
    d = torch.cdist(data.marbles[:, :, :2], cells[None].expand(len(data), -1, -1))  # (M, K, C)
    present = data.marble_mask > 0
    target = heat_map(data.marbles, data.marble_mask, cells)
    nearest = d.argmin(-1)  # (M, K): every marble's nearest cell
    found = (logits.sigmoid().gather(1, nearest) >= 0.5 * target.gather(1, nearest))[present]
    near_any = (d.masked_fill(~present[:, :, None], float("inf")).amin(1) < 0.075)  # (M, C)
    cup_cm = ((cup - data.cup[:, :2]).norm(dim=-1) * 100)[data.has_cup > 0]
    return {"heat_bce": float(nn.functional.binary_cross_entropy_with_logits(logits, target)),
            "cup_cm_mean": float(cup_cm.mean()), "marbles_found": float(found.float().mean()),
            "false_hot_cells_per_frame": float((hot & ~near_any).sum(1).float().mean())}


def split(data: CloudData, layouts: int) -> tuple[CloudData, CloudData]:
    """Hold out the frames of each task's last tenth of layouts (whole layouts, never frames of a seen one)."""
    held = data.layout >= int(0.9 * layouts)
    return data.subset(~held), data.subset(held)


def pretrain(out: Path, layouts: int, frames: int, cfg: TrainConfig, encoder: str = "pointcloud") -> dict:
    data = collect(out, layouts, frames)
    fit, test = split(data, layouts)
    torch.manual_seed(cfg.seed)
    model = CloudLocaliser(encoder)
    progress = train(model, localiser_loss(model, fit, cfg.batch_size), cfg, out / "train", desc="cloud backbone")
    summary = {"encoder": encoder, "tasks": list(CLOUD_TASKS), "layouts_per_task": layouts, "frames_per_layout": frames,
               "frames": len(data), "fit_frames": len(fit), "held_out_frames": len(test), "steps": cfg.steps,
               "batch_size": cfg.batch_size, "lr": cfg.lr, "final_loss": progress["final_loss"],
               "train_seconds": progress["seconds"], "held_out": held_out(model, test), "grid": GRID,
               "sigma": SIGMA, "threads": torch.get_num_threads(), "commit": commit_at_start(),
               "command": " ".join(["python -m ppsmm.cloud_pretraining", *_portable(sys.argv[1:])])}
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(out / "model.safetensors"))
    write_json(out / "pretrain.json", summary)
    return summary


def _portable(argv: list[str]) -> list[str]:
    return ["RUN" if i and argv[i - 1] == "--out" else a for i, a in enumerate(argv)]


def export(run: Path, out_dir: Path, name: str) -> dict:
    """Write `out_dir/{model.safetensors, config.json, MODEL_CARD.md}`: the encoder's backbone as camera `front`."""
    from safetensors.torch import load_file, save_file

    info = read_json(run / "pretrain.json")
    prefix = f"encoder.{BACKBONE_PARTS[info.get('encoder', 'pointcloud')]}."
    state = load_file(str(run / "model.safetensors"))
    tensors = {f"{CAMERA}.{k[len(prefix):]}": v for k, v in state.items() if k.startswith(prefix)}
    if "maps.weight" in state:  # the height map's detector head: what `pointcloud-peaks` starts from
        tensors.update({f"{CAMERA}{DETECTOR_SUFFIX}.{k}": state[f"maps.{k}"] for k in ("weight", "bias")})
    cameras = sorted({k.split(".", 1)[0] for k in tensors})
    summary = {"name": name, "cameras": cameras, "source": "ppsmm.cloud_pretraining (suite layouts)",
               "parameters_per_camera": sum(t.numel() for k, t in tensors.items() if k.startswith(CAMERA + ".")),
               **info}
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / f".{WEIGHTS}.{os.getpid()}.tmp"
    save_file(tensors, str(tmp), metadata={"name": name, "cameras": json.dumps(cameras)})
    os.replace(tmp, out_dir / WEIGHTS)
    write_json(out_dir / "config.json", summary)
    (out_dir / "MODEL_CARD.md").write_text(card_text(name, summary))
    return summary


def card_text(name: str, info: dict) -> str:
    h, encoder = info["held_out"], info.get("encoder", "pointcloud")
    what = {"pointcloud": "The per-point MLP of the proxies' PointNet (`encoders/pointcloud.py`, 3 -> 64 -> 128 -> 256 "
                          "with LayerNorm",
            "pointcloud-bev": "The conv backbone of the height-map encoder (`encoders/pointcloud_bev.py`, 32 x 32 "
                              "height map -> 64 x 16 x 16 features"}[encoder]
    also = "" if encoder == "pointcloud" else " with `--set proxy.encoders.pointcloud=pointcloud-bev`"
    return f"""# Proxy point-cloud backbone `{name}`

{what}, {info['parameters_per_camera']:,} parameters), selected{also} and
`--set proxy.encoder_kwargs.pointcloud/front.backbone={name}/front` (frozen with `...freeze_backbone=true`).

- **Data**: front clouds (512 points, Marble's crop) of the pretraining suite's {', '.join(info['tasks'])}:
  {info['layouts_per_task']} layouts per task from seed {CLOUD_SEED}, up to {info['frames_per_layout']} frames each (the
  first state and random steps of the scripted expert's episode); {info['frames']:,} frames. No Marble scene, no
  demo, validation or evaluation seed.
- **Objective**: from the backbone's features, a {info['grid']} x {info['grid']} heat map of the marbles' table
  positions (Gaussian bumps of {info['sigma'] * 100:.1f} cm) and the cup's position, from the simulator; the
  proxies' point-cloud augmentation on every batch.
- **Training**: {info['steps']} steps of batch {info['batch_size']}, lr {info['lr']}, final loss
  {info['final_loss']:.4f}, {info['train_seconds'] / 60:.0f} min on {info.get('threads', 1)} CPU thread(s).
- **Held-out layouts** (the last tenth of each task's): heat-map BCE {h['heat_bce']:.4f}, cup error
  {h['cup_cm_mean']:.1f} cm; {100 * h['marbles_found']:.0f}% of the marbles found (their cell's probability at
  least half its target), {h['false_hot_cells_per_frame']:.2f} hot cells per frame more than 7.5 cm from every marble.
- **Made by** (commit `{info['commit']}`):

      {info['command']}
      python -m ppsmm.cloud_pretraining --out RUN --export {name}
"""


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="run folder (data, checkpoints, pretrain.json)")
    p.add_argument("--layouts-per-task", type=int, default=800)
    p.add_argument("--frames-per-layout", type=int, default=4)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--encoder", default="pointcloud", choices=sorted(BACKBONE_PARTS),
                   help="whose backbone to pretrain (default: pointcloud, the DP3 PointNet)")
    p.add_argument("--export", metavar="NAME", default=None,
                   help="export a finished run as the shipped backbone NAME instead of training")
    p.add_argument("--export-to", type=Path, default=None, help="export destination (default: shipped backbones)")
    args = p.parse_args(argv)
    for name in ("layouts_per_task", "frames_per_layout", "steps", "batch_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(args, name)}")
    torch.set_num_threads(int(os.environ.get("PPSMM_THREADS", "1")))
    if args.export:
        summary = export(args.out, args.export_to or BACKBONE_DIR / args.export, args.export)
    else:
        start = time.time()
        cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup=100,
                          checkpoint_every=250, log_every=50)
        summary = pretrain(args.out, args.layouts_per_task, args.frames_per_layout, cfg, args.encoder)
        summary["session_seconds"] = round(time.time() - start, 1)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
