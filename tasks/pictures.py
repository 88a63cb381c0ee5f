"""Render a task's sensors side by side to a PNG: camera views, point cloud, microphone spectrograms.

    python -m tasks.pictures --task marble --out marble.png [--seed 0] [--steps 12] [--image-size 128]

`--steps` runs the scripted expert first, so the picture shows a mid-episode state. No torch here: spectrograms
come from scipy.
"""
from __future__ import annotations

import argparse

import numpy as np


def collect(name: str, seed: int, steps: int, image_size: int) -> tuple[dict[str, np.ndarray], str]:
    """Observation after `steps` expert steps from `seed`, and the task's instruction."""
    import tasks

    task = tasks.make(name, image_size=image_size)
    try:
        obs, _ = task.reset(seed=seed)
        expert = task.expert(np.random.default_rng(seed))
        for _ in range(steps):
            obs, _, terminated, truncated, _ = task.step(expert.act(task))
            if terminated or truncated:
                break
        return obs, task.instruction
    finally:
        task.close()


def draw(obs: dict[str, np.ndarray], title: str, out: str) -> None:
    """One panel per sensor key: images as images, clouds as top-down scatter coloured by height, audio as a
    log spectrogram per microphone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.signal import spectrogram

    keys = [k for k in obs if not k.startswith("state/")]
    panels = sum(obs[k].shape[0] if k.startswith("audio/") else 1 for k in keys)
    fig, axes = plt.subplots(1, panels, figsize=(3.2 * panels, 3.4), squeeze=False)
    axes = list(axes[0])
    for key in keys:
        value = obs[key]
        if key.startswith("rgb/"):
            ax = axes.pop(0)
            ax.imshow(value)
            ax.set_title(key)
            ax.axis("off")
        elif key.startswith("pointcloud/"):
            ax = axes.pop(0)
            sc = ax.scatter(value[:, 1], value[:, 0], c=value[:, 2], s=3, cmap="viridis")
            ax.set_title(f"{key} (top view, colour = z)")
            ax.set_xlabel("y (m)")
            ax.set_ylabel("x (m)")
            ax.invert_yaxis()  # far side (-x) at the top, +y to the right: as the front camera sees it
            ax.set_aspect("equal")
            fig.colorbar(sc, ax=ax, fraction=0.046)
        elif key.startswith("audio/"):
            for i, channel in enumerate(value):
                ax = axes.pop(0)
                f, t, sxx = spectrogram(channel, fs=16000, nperseg=256, noverlap=192)
                ax.pcolormesh(t, f / 1000.0, 10 * np.log10(sxx + 1e-12), shading="auto", vmin=-110, vmax=-40)
                rms = np.sqrt(np.mean(channel.astype(np.float64) ** 2))
                ax.set_title(f"{key}[{'left' if i == 0 else 'right'}] rms {20 * np.log10(rms):.1f} dB")
                ax.set_xlabel("t (s)")
                ax.set_ylabel("kHz")
    state = obs.get("state/ee")
    suffix = f"   ee {np.round(state[:3], 3).tolist()} gap {state[3]:.3f}" if state is not None else ""
    fig.suptitle(f'"{title}"{suffix}')
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=12, help="expert steps before the picture")
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args(argv)
    obs, instruction = collect(args.task, args.seed, args.steps, args.image_size)
    draw(obs, instruction, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
