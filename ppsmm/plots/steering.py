"""The steering figure: for a few observations, what each velocity field says at every denoising step and the
action chunk the steered sampler is heading for, projected to the workspace plane (x, y)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

COLOURS = {"base": "#777777", "ref": "#e69f00", "task": "#009e73", "steered": "#3b7dd8", "tuned": "#cc79a7"}


def _clean_estimate(x: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """One-step estimate of the clean chunk from `(x_k, k, v)`: on the path x_k = k eps + (1-k) a with v = eps - a,
    a = x_k - k v. `x, v (B, H, A)`, `k (B,)`."""
    return x - k.reshape(-1, 1, 1) * v


def _plan_xy(chunk: np.ndarray) -> np.ndarray:
    """Physical chunk `(H, A)` of end-effector deltas -> the planned (x, y) path `(H + 1, 2)` from the origin."""
    return np.vstack([[0.0, 0.0], np.cumsum(chunk[:, :2], axis=0)])


def steering_figure(path: dict[str, torch.Tensor], shown: np.ndarray, base, title: str, out: Path) -> None:
    """`path` as recorded by `ppsmm.measure.steered_path`; one row of two panels per shown observation."""
    out.parent.mkdir(parents=True, exist_ok=True)
    std = np.asarray(base.action_std, dtype=np.float32)
    steps = path["x"].shape[0]
    fig, axes = plt.subplots(len(shown), 2, figsize=(9, 3.2 * len(shown)), squeeze=False)
    for row, i in enumerate(shown):
        plan_ax, vel_ax = axes[row]
        for s in range(steps):
            est = _clean_estimate(path["x"][s, i:i + 1], path["k"][s, i:i + 1], path["steered"][s, i:i + 1])
            xy = _plan_xy(base.to_physical(est)[0].numpy())
            plan_ax.plot(xy[:, 0], xy[:, 1], color=plt.cm.Blues(0.25 + 0.75 * s / max(1, steps - 1)), lw=1)
        base_est = _clean_estimate(path["x"][0, i:i + 1], path["k"][0, i:i + 1], path["base"][0, i:i + 1])
        for name, chunk, style in (("base's first estimate", base_est, "--"), ("steered result", path["actions"][i:i + 1], "-")):
            xy = _plan_xy(base.to_physical(chunk)[0].numpy())
            plan_ax.plot(xy[:, 0], xy[:, 1], style, color="black" if style == "-" else COLOURS["base"], lw=2,
                         label=name)
        plan_ax.set_title(f"observation {row + 1}: clean-chunk estimate per step (light = k 1, dark = k 0)",
                          fontsize=8)
        plan_ax.set_xlabel("cumulative action x")
        plan_ax.set_ylabel("cumulative action y")
        plan_ax.legend(fontsize=7)
        ks = path["k"][:, i].numpy()
        for name in ("base", "ref", "task", "tuned", "steered"):
            if name not in path:
                continue
            v = path[name][:, i].numpy() * std  # physical units
            vel_ax.plot(ks, v[:, :, 0].mean(1), color=COLOURS[name], label=f"{name} x")
            vel_ax.plot(ks, v[:, :, 1].mean(1), color=COLOURS[name], ls="--", label=f"{name} y")
        vel_ax.invert_xaxis()
        vel_ax.set_xlabel("flow time k (denoising runs right)")
        vel_ax.set_ylabel("velocity, chunk mean (physical)")
        vel_ax.set_title("velocity fields along the steered path (solid x, dashed y)", fontsize=8)
        vel_ax.legend(fontsize=6, ncol=2)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
