"""Every sensor stream of one observation as one RGB picture (video frames): cameras, cloud, spectrogram."""
from __future__ import annotations

import numpy as np

PANEL = 160  # pixels per panel side


def _upscale(img: np.ndarray, size: int = PANEL) -> np.ndarray:
    ys = np.linspace(0, img.shape[0] - 1, size).astype(int)
    xs = np.linspace(0, img.shape[1] - 1, size).astype(int)
    return img[ys][:, xs]


def _colormap(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> uint8 RGB with matplotlib's viridis."""
    from matplotlib import colormaps

    return (colormaps["viridis"](np.clip(values, 0, 1))[..., :3] * 255).astype(np.uint8)


def cloud_panel(points: np.ndarray, size: int = PANEL) -> np.ndarray:
    """Top-down view of a world-frame cloud `(N, 3)`, coloured by height."""
    img = np.zeros((size, size, 3), np.uint8)
    xy = points[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    uv = ((xy - lo) / np.maximum(hi - lo, 1e-6) * (size - 1)).astype(int)
    z = points[:, 2]
    colours = _colormap((z - z.min()) / max(float(np.ptp(z)), 1e-6))
    img[size - 1 - uv[:, 1], uv[:, 0]] = colours
    return img


def spectrogram_panel(wave: np.ndarray, size: int = PANEL, n_fft: int = 400, hop: int = 160) -> np.ndarray:
    """Log-magnitude STFT of each microphone `(M, T)`, stacked vertically."""
    rows = []
    window = np.hanning(n_fft)
    for channel in wave:
        frames = np.lib.stride_tricks.sliding_window_view(channel, n_fft)[::hop] * window
        mag = np.log10(np.abs(np.fft.rfft(frames, axis=1)).T + 1e-6)[::-1]
        rows.append((mag - mag.min()) / max(float(np.ptp(mag)), 1e-6))
    return _upscale(_colormap(np.concatenate(rows, axis=0)), size)


def observation_frame(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Panels left to right: every RGB camera, then clouds, then spectrograms. `(PANEL, n * PANEL, 3)` uint8."""
    panels = [_upscale(v) for k, v in sorted(obs.items()) if k.startswith("rgb/")]
    panels += [cloud_panel(v) for k, v in sorted(obs.items()) if k.startswith("pointcloud/")]
    panels += [spectrogram_panel(v) for k, v in sorted(obs.items()) if k.startswith("audio/")]
    return np.concatenate(panels, axis=1)


def write_video(path, frames: list[np.ndarray], fps: int = 15) -> None:
    """mp4 (H.264 via the ffmpeg binary bundled with imageio-ffmpeg)."""
    import imageio.v2 as imageio

    with imageio.get_writer(str(path), fps=fps, codec="libx264", quality=6, macro_block_size=16) as writer:
        for frame in frames:
            writer.append_data(frame)


class EpisodeVideos:
    """An `EpisodeHooks.on_frame` hook that keeps the frames (every sensor stream, `observation_frame`) of the
    episodes with the given seeds, and writes one mp4 per seed."""

    def __init__(self, seeds):
        self.frames: dict[int, list[np.ndarray]] = {int(s): [] for s in seeds}

    def __call__(self, env_index: int, seed: int, obs: dict[str, np.ndarray]) -> None:
        if seed in self.frames:
            self.frames[seed].append(observation_frame(obs))

    def write(self, path_for_seed) -> list:
        """Write `path_for_seed(seed)` for every recorded episode; returns the paths written."""
        written = []
        for seed, frames in self.frames.items():
            if frames:
                path = path_for_seed(seed)
                write_video(path, frames)
                written.append(path)
        return written
