"""Episode videos: mp4 (H.264, yuv420p) written with PyAV, the library lerobot writes its videos with, so the
stack has one video writer. Each frame shows every sensor stream (`ppsmm.plots.frames`) under a title bar with
what the evaluation knows: task, method, gamma, seed and how the episode ended."""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from ppsmm.plots.frames import TEXT, cloud_bounds, observation_frame, outcome_line, titled


def _even(frame: np.ndarray) -> np.ndarray:
    """`(H, W, 3)` padded by repeating its last row / column to even H and W: yuv420p stores colour at half
    resolution, so the encoder refuses odd sides."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def write_video(path: Path | str, frames: Iterable[np.ndarray], fps: int = 15) -> None:
    """`frames`, each `(H, W, 3)` uint8 RGB of one size, as an H.264 mp4 at `fps` (odd sides padded to even).
    Frames are encoded as they come: an iterator never holds the whole episode in memory."""
    import av  # lerobot's dependency too; imported here so that plotting alone does not need it

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: a video needs at least one frame, got none")
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("h264", rate=fps)  # libx264 where PyAV's FFmpeg has it (its wheels do)
        stream.height, stream.width = _even(first).shape[:2]
        stream.pix_fmt = "yuv420p"  # what players and browsers decode; rgb24 input is converted by the encoder
        for frame in itertools.chain([first], frames):
            container.mux(stream.encode(av.VideoFrame.from_ndarray(_even(np.ascontiguousarray(frame)),
                                                                   format="rgb24")))
        container.mux(stream.encode())  # flush the frames the encoder still holds


@dataclass(frozen=True)
class VideoTitle:
    """What a video's title bar says besides the seed and the outcome.

    Attributes:
        task: the task's registered name.
        method: the method's label as the evaluation records it (e.g. "base", "pps", "pps/task-proxy@1000").
        gamma: the steering strength, or None where the method does not steer (the base alone).
        schedule: gamma over denoising time, shown when it is not "constant" (`ppsmm eval --steering-schedule`).
    """

    task: str
    method: str
    gamma: float | None = None
    schedule: str = "constant"

    def line(self, seed: int) -> str:
        parts = [self.task, self.method]
        if self.gamma is not None:
            parts.append(f"gamma {self.gamma:g}" + ("" if self.schedule == "constant" else f" ({self.schedule})"))
        return "  |  ".join([*parts, f"seed {seed}"])


class EpisodeVideos:
    """An `EpisodeHooks.on_frame` hook that keeps the observations of the episodes with the given seeds, and
    writes one mp4 per seed. Frames are drawn when writing: the outcome, known only at an episode's end, is in
    the title of every frame, and one cloud box per episode (`cloud_bounds`) keeps the cloud panel still."""

    def __init__(self, seeds: Iterable[int], title: VideoTitle):
        self.title = title
        self.observations: dict[int, list[dict[str, np.ndarray]]] = {int(s): [] for s in seeds}

    @property
    def seeds(self) -> list[int]:
        return list(self.observations)

    def __call__(self, env_index: int, seed: int, obs: dict[str, np.ndarray]) -> None:
        if seed in self.observations:
            self.observations[seed].append({k: np.array(v) for k, v in obs.items()})

    def frames(self, seed: int, row: dict | None) -> Iterator[np.ndarray]:
        """The frames `(H, W, 3)` uint8 of episode `seed`, drawn one at a time; `row`: its evaluation row
        (`success`, `outcome`), or None where it is not known."""
        episode = self.observations[seed]
        clouds = {k: cloud_bounds([obs[k] for obs in episode]) for k in episode[0] if k.startswith("pointcloud/")}
        ended = outcome_line(None, None) if row is None else outcome_line(bool(row["success"]), row.get("outcome"))
        lines = [(self.title.line(seed), TEXT), ended]
        return (titled(observation_frame(obs, clouds), lines) for obs in episode)

    def write(self, path_for_seed: Callable[[int], Path], rows: Sequence[dict] = ()) -> list[Path]:
        """Write `path_for_seed(seed)` for every recorded episode, its outcome taken from `rows` (an evaluation's
        `per_episode`); returns the paths written."""
        by_seed = {int(r["seed"]): r for r in rows}
        written = []
        for seed, episode in self.observations.items():
            if episode:
                path = path_for_seed(seed)
                write_video(path, self.frames(seed, by_seed.get(seed)))
                written.append(path)
        return written
