"""Every sensor stream of one observation as one RGB picture (video frames): cameras, cloud, spectrogram, each
under a caption, the whole under a title bar. Pure numpy + Pillow (its built-in bitmap font: no font files)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

PANEL = 160  # pixels per panel side
LINE = 13  # pixels per text line of Pillow's built-in bitmap font (11 px glyphs + 2 px leading)
PAD = 4  # pixels of margin around text
CLOUD_BACKGROUND = (236, 236, 236)  # light grey: viridis's dark low end stays visible on it
CLOUD_DOT = 3  # px side of a point's square: single pixels vanish when 512 points spread over 160 x 160
SCALE_BAR = 4  # px width of the cloud panel's height scale
TEXT = (20, 20, 20)
BAR = (250, 250, 250)
SUCCESS, FAILURE = (0, 120, 40), (190, 20, 20)

Bounds = tuple[np.ndarray, np.ndarray]
"""(lo, hi), each `(3,)`: the world box a cloud panel shows (x, y) and colours by (z)."""


def _upscale(img: np.ndarray, size: int = PANEL) -> np.ndarray:
    ys = np.linspace(0, img.shape[0] - 1, size).astype(int)
    xs = np.linspace(0, img.shape[1] - 1, size).astype(int)
    return img[ys][:, xs]


def _colormap(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> uint8 RGB with matplotlib's viridis."""
    from matplotlib import colormaps

    return (colormaps["viridis"](np.clip(values, 0, 1))[..., :3] * 255).astype(np.uint8)


def cloud_bounds(clouds: Sequence[np.ndarray]) -> Bounds:
    """The box holding every point of `clouds` (each `(N, 3)`), x and y widened to a common square so that one
    metre is as many pixels along both axes. One box for a whole episode keeps its frames from jumping."""
    points = np.concatenate([np.asarray(c, np.float64).reshape(-1, 3) for c in clouds])
    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, max(float(np.max(hi[:2] - lo[:2])), 1e-6) / 2 * 1.05  # 5%: dots off the edge
    lo[:2], hi[:2] = centre[:2] - half, centre[:2] + half
    return lo, hi


def cloud_panel(points: np.ndarray, bounds: Bounds | None = None, size: int = PANEL) -> np.ndarray:
    """Top-down view of a world-frame cloud `(N, 3)` inside `bounds` (default: its own, `cloud_bounds`), turned
    as the front camera sees the table (far side, -x, at the top; +y to the right; as `tasks.pictures` draws it),
    each point a `CLOUD_DOT` px square coloured by height (viridis: low dark, high yellow), with that colour scale
    as a bar along the right edge (bottom: the box's floor, top: its ceiling). Returns `(size, size, 3)` uint8."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    lo, hi = cloud_bounds([points]) if bounds is None else bounds
    img = np.empty((size, size, 3), np.uint8)
    img[:] = CLOUD_BACKGROUND
    img[:, -SCALE_BAR:] = _colormap(np.linspace(1, 0, size))[:, None]
    side = size - SCALE_BAR - 2  # the points' square, clear of the bar
    if not len(points):
        return img
    points = points[np.argsort(points[:, 2])]  # higher points drawn last: they hide what is below, as seen from above
    xy = (points[:, :2] - lo[:2]) / np.maximum(hi[:2] - lo[:2], 1e-6) * (side - 1)
    rows, cols = xy[:, 0].round().astype(int) + (size - side) // 2, xy[:, 1].round().astype(int)
    colours = _colormap((points[:, 2] - lo[2]) / max(float(hi[2] - lo[2]), 1e-6))
    for dr in range(-(CLOUD_DOT // 2), CLOUD_DOT - CLOUD_DOT // 2):
        for dc in range(-(CLOUD_DOT // 2), CLOUD_DOT - CLOUD_DOT // 2):
            r, c = rows + dr, cols + dc
            inside = (r >= 0) & (r < size) & (c >= 0) & (c < side)
            img[r[inside], c[inside]] = colours[inside]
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


def text_bar(lines: Sequence[tuple[str, tuple[int, int, int]]], width: int) -> np.ndarray:
    """`(text, colour)` lines left-aligned on a light bar `(PAD * 2 + LINE * len(lines), width, 3)` uint8; text
    wider than the bar is cut at its right edge."""
    height = 2 * PAD + LINE * len(lines)
    image = Image.new("RGB", (width, height + height % 2), BAR)  # even: H.264's yuv420p halves both sides
    draw, font = ImageDraw.Draw(image), ImageFont.load_default_imagefont()
    for i, (text, colour) in enumerate(lines):
        draw.text((PAD, PAD + i * LINE), text, fill=colour, font=font)
    return np.asarray(image)


def _captioned(panel: np.ndarray, caption: str) -> np.ndarray:
    return np.concatenate([text_bar([(caption, TEXT)], panel.shape[1]), panel], axis=0)


def observation_frame(obs: dict[str, np.ndarray], cloud_box: dict[str, Bounds] | None = None) -> np.ndarray:
    """Captioned panels left to right: every RGB camera, then clouds (in `cloud_box[key]`, default: their own
    bounds), then spectrograms. `(PANEL + caption, n * PANEL, 3)` uint8."""
    box = cloud_box or {}
    panels = [_captioned(_upscale(v), k) for k, v in sorted(obs.items()) if k.startswith("rgb/")]
    panels += [_captioned(cloud_panel(v, box.get(k)), f"{k} (top)")
               for k, v in sorted(obs.items()) if k.startswith("pointcloud/")]
    panels += [_captioned(spectrogram_panel(v), k) for k, v in sorted(obs.items()) if k.startswith("audio/")]
    return np.concatenate(panels, axis=1)


def outcome_line(success: bool | None, outcome: str | None) -> tuple[str, tuple[int, int, int]]:
    """How an episode ended, as a title line: "success", or "failure: <the task's label>" in red; `success`
    None: not known (the episode never ended)."""
    if success is None:
        return "outcome unknown", TEXT
    label = outcome or ("success" if success else "failure")
    if success:
        return label, SUCCESS
    return (label if label == "failure" else f"failure: {label}"), FAILURE


def titled(frame: np.ndarray, lines: Sequence[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """`frame` `(H, W, 3)` under a title bar of `lines`: `(H + bar, W, 3)` uint8."""
    return np.concatenate([text_bar(lines, frame.shape[1]), frame], axis=0)
