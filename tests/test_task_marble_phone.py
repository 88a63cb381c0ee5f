"""The two cross-modality tasks hide their cue from RGB and show it in the extra sensor (docs/design.md sec. 2)."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

import tasks
from tasks import scene
from tasks.marble import camouflage_contrast, points_near

SEEDS = range(8)
CONTRAST_MEAN_BOUND = 0.8
"""camouflaged marbles: mean contrast over poses (measured on 20 seeds: front 0.34, wrist 0.58 table-std)."""
CONTRAST_MAX_BOUND = 2.0
"""and any single pose (measured max: front 0.81, wrist 1.53)."""
VISIBLE_MIN_BOUND = 3.0
"""coloured marbles (camouflage=False) are above this in every pose (measured min: front 4.4, wrist 4.0)."""
MIN_CLOUD_POINTS = 10
"""points of the 512-point cloud within 2 cm of each marble (96 px depth, 3 marbles, 30 seeds: min 14, mean 20)."""


def _contrasts(camouflage: bool) -> dict[str, list[float]]:
    task = tasks.make("marble", camouflage=camouflage)
    out: dict[str, list[float]] = {"front": [], "wrist": []}
    try:
        for seed in SEEDS:
            task.reset(seed=seed)
            out["front"] += [camouflage_contrast(task, "front", m) for m in task.objects.values()]
            marble = task.objects["marble0"]
            task.gripper.reset(task.data, marble.pos(task.data) + np.array([0.0, 0.0, 0.09]))
            mujoco.mj_forward(task.model, task.data)
            out["wrist"].append(camouflage_contrast(task, "wrist", marble))
    finally:
        task.close()
    assert all(c is not None for v in out.values() for c in v), "a marble is out of view"
    return out


def test_camouflaged_marbles_blend_into_the_table_in_both_cameras() -> None:
    for camera, values in _contrasts(camouflage=True).items():
        assert np.mean(values) < CONTRAST_MEAN_BOUND, f"{camera}: mean contrast {np.mean(values):.2f}"
        assert np.max(values) < CONTRAST_MAX_BOUND, f"{camera}: max contrast {np.max(values):.2f}"


def test_coloured_marbles_stand_out() -> None:
    for camera, values in _contrasts(camouflage=False).items():
        assert np.min(values) > VISIBLE_MIN_BOUND, f"{camera}: min contrast {np.min(values):.2f}"


def test_point_cloud_sees_every_marble() -> None:
    task = tasks.make("marble", num_marbles=3)
    try:
        for seed in SEEDS:
            cloud = task.reset(seed=seed)[0]["pointcloud/front"]
            assert np.all(cloud >= scene.WORKSPACE_LO - 1e-5) and np.all(cloud <= scene.WORKSPACE_HI + 1e-5)
            for marble in task.objects.values():
                n = points_near(cloud, marble.pos(task.data), 0.02, scene.TABLE_Z + task.config.cloud_min_height)
                assert n >= MIN_CLOUD_POINTS, f"seed {seed}: {marble.name} has {n} cloud points"
    finally:
        task.close()


def _phone_run(ringing: int, seed: int, steps: int = 4) -> list[dict]:
    task = tasks.make("phone", ringing_index=ringing)
    try:
        obs = [task.reset(seed=seed)[0]]
        for _ in range(steps):
            obs.append(task.step(np.array([0.01, -0.01, -0.005, 0.0], np.float32))[0])
    finally:
        task.close()
    return obs


@pytest.mark.parametrize("seed", [0, 5])
def test_which_phone_rings_changes_audio_but_not_a_pixel(seed: int) -> None:
    a, b = _phone_run(0, seed), _phone_run(1, seed)
    for oa, ob in zip(a, b):
        assert np.array_equal(oa["rgb/front"], ob["rgb/front"]) and np.array_equal(oa["rgb/wrist"], ob["rgb/wrist"])
        assert np.array_equal(oa["state/ee"], ob["state/ee"])
        assert not np.allclose(oa["audio/mics"], ob["audio/mics"])


def test_mic_level_difference_points_to_the_ringing_phone() -> None:
    checked = 0
    for ringing in range(3):
        task = tasks.make("phone", ringing_index=ringing)
        try:
            for seed in range(8):
                obs = task.reset(seed=seed)[0]
                dy = task.ringing_phone().pos(task.data)[1] - task.gripper.ee_pos(task.data)[1]
                if abs(dy) < 0.05:
                    continue
                rms = np.sqrt(np.mean(obs["audio/mics"].astype(np.float64) ** 2, axis=1))
                level_db = 20 * np.log10(rms[0] / rms[1])  # left (+y) mic over right
                assert np.sign(level_db) == np.sign(dy), f"seed {seed}, phone {ringing}: {level_db:.1f} dB, dy {dy:.3f}"
                checked += 1
        finally:
            task.close()
    assert checked >= 10


def test_episode_outcomes_label_how_an_episode_ended():
    import tasks

    phone = tasks.make("phone", max_steps=2)
    phone.reset(seed=0)
    info = {}
    for _ in range(2):
        *_, info = phone.step(np.zeros(4, np.float32))
    assert info["outcome"] == "no phone lifted"
    marble = tasks.make("marble", max_steps=1)
    marble.reset(seed=0)
    *_, info = marble.step(np.zeros(4, np.float32))
    assert info["outcome"] == "0 of 2 marbles in the cup"


def test_phone_outcome_tells_a_silent_phone_lift_from_a_success():
    import tasks

    phone = tasks.make("phone")
    phone.reset(seed=0)
    expert = phone.expert(np.random.default_rng(0))
    for _ in range(phone.max_steps):
        *_, terminated, truncated, info = phone.step(expert.act(phone))
        if terminated or truncated:
            break
    assert info["outcome"] == "success"
    phone.ringing = (phone.ringing + 1) % phone.config.num_phones  # the lifted phone is now a silent one
    assert phone.outcome() == "no phone lifted"  # ... but it was never seen lifted while silent
    phone.step(np.array([0, 0, 0, 1], np.float32))  # still held aloft: now a silent phone is lifted
    assert phone.outcome() == "lifted a silent phone"
    phone.ringing = (phone.ringing - 1) % phone.config.num_phones
    assert phone.outcome() == "success after lifting a silent phone"
