"""Episode videos: the PyAV writer round-trips frames, the title says what the evaluation knows, the cloud panel
shows its points on a still background."""
import av
import numpy as np
import pytest

from ppsmm.plots.frames import (CLOUD_BACKGROUND, PANEL, SCALE_BAR, cloud_bounds, cloud_panel, observation_frame,
                                outcome_line)
from ppsmm.plots.video import EpisodeVideos, VideoTitle, write_video


def _read(path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def test_write_video_round_trips_count_and_size(tmp_path):
    path = tmp_path / "v.mp4"
    frames = [np.full((48, 64, 3), 40 * i, np.uint8) for i in range(5)]
    write_video(path, frames, fps=15)
    back = _read(path)
    assert len(back) == 5 and back[0].shape == (48, 64, 3)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
    assert abs(int(back[3].mean()) - 120) < 8  # lossy, but the picture is the one written


def test_write_video_pads_odd_sides_and_refuses_none(tmp_path):
    write_video(tmp_path / "odd.mp4", (np.zeros((33, 51, 3), np.uint8) for _ in range(2)))
    assert _read(tmp_path / "odd.mp4")[0].shape == (34, 52, 3)
    with pytest.raises(ValueError, match="at least one frame"):
        write_video(tmp_path / "none.mp4", [])


def test_cloud_panel_draws_dots_coloured_by_height_in_fixed_bounds():
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.2]], np.float32)
    bounds = (np.array([-0.2, -0.2, 0.0]), np.array([0.2, 0.2, 0.2]))
    img = cloud_panel(points, bounds)
    area = img[:, :PANEL - SCALE_BAR - 2]  # the points' square, left of the height scale
    rows, cols = np.nonzero(np.any(area != CLOUD_BACKGROUND, axis=-1))
    assert img.shape == (PANEL, PANEL, 3) and 2 * 4 <= len(rows) <= 2 * 9  # two dots of a few pixels each
    high = cols > area.shape[1] / 2  # (0.1, 0.1): +y is right of the centre, +x (the near side) below it
    assert np.all(rows[high] > area.shape[0] / 2)
    assert area[rows[~high], cols[~high]].sum(-1).max() < area[rows[high], cols[high]].sum(-1).min()  # dark: low
    alone = cloud_panel(points[:1], bounds)  # the same box: a point stays where it was
    assert np.array_equal(alone[rows[~high], cols[~high]], img[rows[~high], cols[~high]])
    scale = img[:, -SCALE_BAR:].sum(-1)
    assert scale[0].min() > scale[-1].max()  # the scale's top is the bright (high) end


def test_cloud_bounds_are_square_in_xy_and_hold_every_point():
    lo, hi = cloud_bounds([np.array([[0.0, 0.0, 0.0]]), np.array([[0.4, 0.1, 0.3]])])
    assert np.isclose(hi[0] - lo[0], hi[1] - lo[1]) and np.all(lo <= 0.0) and hi[0] >= 0.4 and hi[2] == 0.3


def test_outcome_line_tells_success_from_failure():
    assert outcome_line(True, "success")[0] == "success"
    assert outcome_line(False, "no phone lifted")[0] == "failure: no phone lifted"
    assert outcome_line(None, None)[0] == "outcome unknown"
    assert outcome_line(True, None)[1] != outcome_line(False, None)[1]


def _obs(step: int) -> dict[str, np.ndarray]:
    return {"rgb/front": np.full((24, 24, 3), 10 * step, np.uint8), "state/ee": np.zeros(4, np.float32),
            "pointcloud/front": np.random.default_rng(step).uniform(-0.2, 0.2, (64, 3)).astype(np.float32),
            "audio/mics": np.random.default_rng(step).normal(size=(2, 1600)).astype(np.float32)}


def test_observation_frame_has_one_captioned_panel_per_stream():
    frame = observation_frame(_obs(0))
    assert frame.dtype == np.uint8 and frame.shape[1] == 3 * PANEL and frame.shape[0] > PANEL


def test_episode_videos_title_every_frame_with_the_outcome(tmp_path):
    videos = EpisodeVideos([7], VideoTitle("phone", "pps", 0.4))
    for step in range(3):
        videos(0, 7, _obs(step))
        videos(1, 8, _obs(step))  # not a recorded seed
    assert VideoTitle("phone", "pps", 0.4).line(7) == "phone  |  pps  |  gamma 0.4  |  seed 7"
    assert VideoTitle("phone", "base").line(7) == "phone  |  base  |  seed 7"
    won, lost = (list(videos.frames(7, {"seed": 7, "success": s, "outcome": o}))
                 for s, o in ((True, "success"), (False, "no phone lifted")))
    assert len(won) == 3 and won[0].shape == lost[0].shape and won[0].shape[0] % 2 == 0
    body = slice(won[0].shape[0] - PANEL, None)
    assert not np.array_equal(won[0], lost[0]) and np.array_equal(won[0][body], lost[0][body])  # the title differs
    paths = videos.write(lambda seed: tmp_path / f"seed{seed}.mp4", [{"seed": 7, "success": True}])
    assert paths == [tmp_path / "seed7.mp4"] and len(_read(paths[0])) == 3
