"""Seeded object layouts on the table: rejection sampling of non-overlapping footprints."""
from __future__ import annotations

import numpy as np

LAYOUT_LO = np.array([-0.14, -0.16])
LAYOUT_HI = np.array([0.14, 0.16])
"""xy region objects are placed in: inside the front camera's view and the gripper's reach."""
PERTURB_LO = LAYOUT_LO - 0.03
PERTURB_HI = LAYOUT_HI + 0.03
"""a displaced object may land a little further out (it must avoid the gripper and every other object)."""


def sample_xy(rng: np.random.Generator, radii: list[float], occupied: list[tuple[np.ndarray, float]] | None = None,
              gap: float = 0.02, lo: np.ndarray = LAYOUT_LO, hi: np.ndarray = LAYOUT_HI,
              tries: int = 200, restarts: int = 50) -> list[np.ndarray]:
    """Positions (2,) for footprints of the given radii, at least `gap` apart from each other and `occupied`.

    Objects are placed one after another by rejection sampling; when one does not fit, the whole set is drawn
    again (greedy placement can jam a crowded table that a fresh draw fills easily).

    Args:
        radii: footprint radius of each new object (m).
        occupied: (xy, radius) of things already placed (the cup, a target patch, the gripper).
    Raises:
        RuntimeError if no layout is found in `restarts` draws (the region is too small for the objects).
    """
    for _ in range(restarts):
        out = _try_place(rng, radii, list(occupied or []), gap, lo, hi, tries)
        if out is not None:
            return out
    raise RuntimeError(f"could not place objects of radii {np.round(radii, 3).tolist()} beside {len(occupied or [])} "
                       f"occupied spots with gap {gap} in the box lo={lo.tolist()} hi={hi.tolist()}")


def _try_place(rng: np.random.Generator, radii: list[float], placed: list[tuple[np.ndarray, float]], gap: float,
               lo: np.ndarray, hi: np.ndarray, tries: int) -> list[np.ndarray] | None:
    out: list[np.ndarray] = []
    for radius in radii:
        for _ in range(tries):
            xy = rng.uniform(lo + radius, hi - radius)
            if all(np.linalg.norm(xy - p) >= radius + r + gap for p, r in placed):
                break
        else:
            return None
        placed.append((xy, radius))
        out.append(xy)
    return out


def yaw_quat(yaw: float) -> np.ndarray:
    """(4,) wxyz quaternion of a rotation by `yaw` radians about world z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def random_quat(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random unit quaternion (4,) wxyz (for spheres, so their texture shows a random patch)."""
    q = rng.standard_normal(4)
    return q / np.linalg.norm(q)
