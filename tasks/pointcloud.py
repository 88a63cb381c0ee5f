"""Depth image -> world-frame point cloud -> workspace crop -> fixed-size farthest-point sample (docs/design.md sec. 2).

Pure numpy (open3d only inside `farthest_point_sample`), so the geometry can be tested without a simulator.

MuJoCo camera convention: the camera looks along -z of its own frame, +x is image right, +y is image up;
`data.cam_xmat[i].reshape(3, 3)` rotates camera-frame vectors into the world, `data.cam_xpos[i]` is its origin.
`mujoco.Renderer` (depth enabled) returns linear depth in metres measured along the optical axis (not along the
ray), with image row 0 at the top.
"""
from __future__ import annotations

import numpy as np


def _check_shape(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if value.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {value.shape}")
    return value


def camera_rays(height: int, width: int, fovy_deg: float) -> np.ndarray:
    """Camera-frame direction of each pixel centre, scaled so its z component is -1.

    Returns (H*W, 3) float64 in row-major pixel order (row 0 = top). Multiplying by the pixel's depth gives the
    camera-frame point, because MuJoCo depth is the distance along the optical axis (-z).
    """
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy_deg must be in (0, 180), got {fovy_deg}")
    # Square pixels: MuJoCo derives the horizontal field of view from fovy and the aspect ratio.
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    cols = (np.arange(width) + 0.5 - 0.5 * width) / focal
    rows = (0.5 * height - (np.arange(height) + 0.5)) / focal  # row 0 is the top: largest +y
    x, y = np.meshgrid(cols, rows)  # (H, W) each
    return np.stack([x.ravel(), y.ravel(), -np.ones(height * width)], axis=1)


def depth_to_world_points(depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_xmat: np.ndarray,
                          max_depth: float | None = None) -> np.ndarray:
    """Back-project a MuJoCo depth image into world coordinates.

    Args:
        depth: (H, W) linear depth in metres along the optical axis.
        fovy_deg: vertical field of view of the camera (`model.cam_fovy[i]`).
        cam_pos: (3,) camera origin in the world (`data.cam_xpos[i]`).
        cam_xmat: (3, 3) world-from-camera rotation (`data.cam_xmat[i].reshape(3, 3)`).
        max_depth: if given, pixels with depth >= max_depth (the far plane: background / sky) and non-finite
            pixels are dropped, so the result may hold fewer than H*W points. If None, every pixel is kept.

    Returns:
        (H*W, 3) float32 world XYZ in row-major pixel order (or fewer rows when `max_depth` drops some).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    cam_pos = _check_shape("cam_pos", cam_pos, (3,))
    cam_xmat = _check_shape("cam_xmat", cam_xmat, (3, 3))
    rays = camera_rays(depth.shape[0], depth.shape[1], fovy_deg)
    flat = depth.ravel()
    if max_depth is not None:
        keep = np.isfinite(flat) & (flat < max_depth)
        rays, flat = rays[keep], flat[keep]
    points_cam = rays * flat[:, None]
    return (points_cam @ cam_xmat.T + cam_pos).astype(np.float32)


def crop_points(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Keep the points inside the closed axis-aligned box [lo, hi]. (N, 3) -> (N', 3), same dtype."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    lo = _check_shape("lo", lo, (3,))
    hi = _check_shape("hi", hi, (3,))
    if np.any(lo > hi):
        raise ValueError(f"crop box needs lo <= hi per axis, got lo={lo.tolist()} hi={hi.tolist()}")
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    return points[inside]


def farthest_point_sample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Down-sample to exactly `n` points with open3d's farthest-point sampling.

    open3d always starts from index 0, so the points are permuted with `rng` first: the start point (and hence
    the sample) is random but reproducible for a seeded `rng`. With fewer than `n` input points, all are kept
    and the rest is filled by repeating points chosen with `rng`, so encoders always see a fixed (n, 3).

    Args:
        points: (N, 3) with N >= 1.
        n: number of points wanted, >= 1.
    Returns:
        (n, 3) float32, every row one of the input points.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise ValueError("farthest_point_sample got an empty point cloud (nothing inside the crop box?)")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    order, extra = sample_draws(len(points), n, rng)
    shuffled = points[order]
    if extra is not None:
        return np.concatenate([shuffled, shuffled[extra]], axis=0)
    return _open3d_fps(shuffled, n)


def sample_draws(num_points: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
    """What `farthest_point_sample` of `num_points` points draws from `rng`: the permutation, and with no more
    than `n` points the repeated indices that fill the sample (None otherwise). Drawn alone, it advances `rng`
    exactly as a sample would (a step whose cloud nobody reads, `MarbleTask.skip_observation`)."""
    order = rng.permutation(num_points)
    extra = rng.integers(0, num_points, size=n - num_points) if num_points <= n else None
    return order, extra


def _open3d_fps(points: np.ndarray, n: int) -> np.ndarray:
    import open3d as o3d  # lazy: ~600 MB library, only the sensor pipeline needs it (docs/design.md sec. 5)

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    sampled = cloud.farthest_point_down_sample(n)
    # float32 -> float64 -> float32 is exact, so the rows are bit-identical to input rows.
    return np.asarray(sampled.points, dtype=np.float32)
