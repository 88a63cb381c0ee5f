"""Depth back-projection, workspace crop and farthest-point sampling (tasks/pointcloud.py)."""
from __future__ import annotations

import numpy as np
import pytest

from tasks.pointcloud import crop_points, depth_to_world_points, farthest_point_sample


def look_at(cam_pos: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-from-camera rotation of a MuJoCo camera at cam_pos looking at target (columns: x right, y up, z back)."""
    back = cam_pos - target
    back = back / np.linalg.norm(back)
    right = np.cross(up, back)
    right = right / np.linalg.norm(right)
    return np.stack([right, np.cross(back, right), back], axis=1)


def plane_depth(cam_pos, xmat, fovy_deg, h, w, normal, offset) -> np.ndarray:
    """Closed-form depth image (along the optical axis) of the world plane normal . x = offset."""
    focal = 0.5 * h / np.tan(np.deg2rad(fovy_deg) / 2)
    u = (np.arange(w) + 0.5 - w / 2) / focal
    v = (h / 2 - np.arange(h) - 0.5) / focal
    uu, vv = np.meshgrid(u, v)
    dirs = np.stack([uu, vv, -np.ones_like(uu)], -1) @ xmat.T  # world ray with camera-z component -1
    return (offset - normal @ cam_pos) / (dirs @ normal)


def test_frontal_plane_centre_and_extent():
    cam_pos, xmat = np.array([0.2, -1.0, 0.8]), look_at(np.array([0.2, -1.0, 0.8]), np.array([0.2, 0.0, 0.8]))
    h, w, fovy, d = 31, 41, 60.0, 1.5
    pts = depth_to_world_points(np.full((h, w), d), fovy, cam_pos, xmat).reshape(h, w, 3)
    assert pts.dtype == np.float32
    np.testing.assert_allclose(pts[..., 1], -1.0 + d, atol=1e-5)  # the plane y = 0.5 in front of the camera
    np.testing.assert_allclose(pts[h // 2, w // 2], [0.2, 0.5, 0.8], atol=1e-5)
    # Row 0 is the top of the image; the vertical extent follows fovy (pixel centres: half a pixel inside).
    top = 0.8 + d * np.tan(np.deg2rad(fovy / 2)) * (h - 1) / h
    assert pts[0, w // 2, 2] == pytest.approx(top, abs=1e-5)
    assert pts[0, 0, 0] < 0.2 < pts[0, -1, 0]  # column 0 is image left = camera -x


def test_tilted_plane_lands_on_the_plane():
    cam_pos = np.array([0.6, -0.7, 0.9])
    xmat = look_at(cam_pos, np.array([0.0, 0.1, 0.0]))
    normal, offset = np.array([0.0, 0.0, 1.0]), 0.05  # a table top at z = 0.05
    depth = plane_depth(cam_pos, xmat, 45.0, 24, 32, normal, offset)
    pts = depth_to_world_points(depth, 45.0, cam_pos, xmat)
    assert pts.shape == (24 * 32, 3)
    np.testing.assert_allclose(pts @ normal, offset, atol=1e-5)


def test_far_plane_pixels_dropped_when_asked():
    depth = np.full((4, 5), 2.0)
    depth[0, :] = 10.0
    xmat = np.eye(3)
    assert depth_to_world_points(depth, 60.0, np.zeros(3), xmat).shape == (20, 3)
    depth[1, 0] = np.inf
    assert depth_to_world_points(depth, 60.0, np.zeros(3), xmat, max_depth=10.0).shape == (14, 3)


def test_matches_a_mujoco_render():
    """The conventions (depth along the axis, row 0 top, cam_xmat) checked against a real MuJoCo depth render."""
    mujoco = pytest.importorskip("mujoco")
    xml = """<mujoco><visual><quality shadowsize="0" offsamples="0"/><map znear="0.01" zfar="50"/></visual>
      <worldbody><geom type="plane" size="5 5 0.1" pos="0 0 0.05"/>
      <camera name="cam" pos="0.6 -0.7 0.9" xyaxes="0.76 0.65 0 -0.4 0.47 0.79" fovy="50"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        renderer = mujoco.Renderer(model, 48, 64)
    except Exception as err:  # no EGL/OSMesa on this machine
        pytest.skip(f"no headless renderer: {err}")
    renderer.enable_depth_rendering()
    renderer.update_scene(data, camera="cam")
    depth = renderer.render()
    renderer.close()
    pts = depth_to_world_points(depth, float(model.cam_fovy[0]), data.cam_xpos[0], data.cam_xmat[0].reshape(3, 3))
    np.testing.assert_allclose(pts[:, 2], 0.05, atol=1e-4)  # measured error 5.5e-7 m


def test_crop_keeps_the_box():
    pts = np.array([[0, 0, 0], [1, 1, 1], [0.5, 0.2, 0.9], [-0.1, 0.5, 0.5], [0.5, 0.5, 1.2]], np.float32)
    kept = crop_points(pts, np.zeros(3), np.ones(3))
    np.testing.assert_array_equal(kept, pts[:3])
    with pytest.raises(ValueError, match="lo <= hi"):
        crop_points(pts, np.ones(3), np.zeros(3))


def test_fps_exact_count_subset_and_deterministic():
    pts = np.random.default_rng(0).uniform(-1, 1, size=(2000, 3)).astype(np.float32)
    a = farthest_point_sample(pts, 128, np.random.default_rng(5))
    b = farthest_point_sample(pts, 128, np.random.default_rng(5))
    c = farthest_point_sample(pts, 128, np.random.default_rng(6))
    assert a.shape == (128, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    rows = {tuple(p) for p in pts}
    assert all(tuple(p) in rows for p in a)
    assert len({tuple(p) for p in a}) == 128  # FPS never picks a point twice


def test_fps_spreads_points_better_than_random():
    pts = np.random.default_rng(1).uniform(0, 1, size=(3000, 3)).astype(np.float32)

    def min_gap(sample: np.ndarray) -> float:
        d = np.linalg.norm(sample[:, None] - sample[None], axis=-1)
        return float(d[~np.eye(len(sample), dtype=bool)].min())

    fps = farthest_point_sample(pts, 64, np.random.default_rng(0))
    rand = pts[np.random.default_rng(0).choice(len(pts), 64, replace=False)]
    assert min_gap(fps) > 2 * min_gap(rand)


def test_fps_pads_small_clouds_and_rejects_empty():
    pts = np.arange(15, dtype=np.float32).reshape(5, 3)
    out = farthest_point_sample(pts, 12, np.random.default_rng(0))
    assert out.shape == (12, 3)
    assert {tuple(p) for p in out} == {tuple(p) for p in pts}  # every input point kept, rest are repeats
    np.testing.assert_array_equal(out, farthest_point_sample(pts, 12, np.random.default_rng(0)))
    with pytest.raises(ValueError, match="empty"):
        farthest_point_sample(np.zeros((0, 3)), 4, np.random.default_rng(0))
