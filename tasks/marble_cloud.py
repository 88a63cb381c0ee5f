"""Where the marbles are, read off Marble's front point cloud by fixed geometry alone (no learning, no simulator state).

The control for the point-cloud probe (`ppsmm.diagnostics.marble_probe`): if this readout finds the marbles, the
cloud the proxies see holds the answer, and what a learned encoder loses of it is the encoder's. At an episode's
first frame only three things stand on the table: the cup (walls `CUP_HEIGHT` tall), the marbles (at most
`2 * MARBLE_RADIUS` tall) and, far above them, the gripper at its home height. So:

1. the cup: the centre of the bounding box, in x and y, of the points between the marbles' top and `CUP_ZONE_TOP`
   (only the cup's walls are there; measured on seeds 3000-3029: within 4 mm of the cup's true centre);
2. marble candidates: the points no taller than a marble and farther than `CUP_CLEARANCE` from that centre
   (the cup's own low wall points go; `place` keeps a marble at least 12.7 cm from the cup's centre);
3. `count` times: the candidate with the most candidates within `NEIGHBOURHOOD` of it names a marble, which is
   put at the mean x, y of those neighbours; the candidates within `SEPARATION` of it are then removed.

The front camera sees one side of each sphere, so the mean of its points sits about half a centimetre towards the
camera from the centre; the readout keeps that bias (it is what the cloud gives) rather than fitting it away.
"""
from __future__ import annotations

import numpy as np

from tasks import scene
from tasks.objects import CUP_FOOTPRINT, MARBLE_RADIUS, OBJECT_GAP

MARBLE_TOP = scene.TABLE_Z + 2 * MARBLE_RADIUS + 0.005
"""the highest a marble's point can be (its diameter, plus 5 mm of depth noise)."""
CUP_ZONE_TOP = scene.TABLE_Z + 0.10
"""below the gripper's home height (its lowest point measured at >= 17 cm at reset), above the cup's rim (5.5 cm)."""
CUP_CLEARANCE = CUP_FOOTPRINT + 0.02
"""the cup's circumscribed radius plus 2 cm for the error of its estimated centre."""
NEIGHBOURHOOD = 4 * MARBLE_RADIUS / 3
"""2 cm: a marble's visible points lie within it of one another's mean."""
SEPARATION = 2 * MARBLE_RADIUS + OBJECT_GAP / 2
"""5 cm: less than two marbles' closest centres (diameter plus the 4 cm layout gap), more than one marble's spread."""


def cup_centre(cloud: np.ndarray) -> np.ndarray | None:
    """`(N, 3)` cloud -> the cup's `(2,)` x, y (step 1), or None when no point is cup-tall."""
    tall = cloud[(cloud[:, 2] > MARBLE_TOP) & (cloud[:, 2] < CUP_ZONE_TOP), :2]
    return None if len(tall) == 0 else (tall.min(0) + tall.max(0)) / 2


def marble_candidates(cloud: np.ndarray) -> np.ndarray:
    """`(N, 3)` cloud -> the `(K, 2)` x, y of the points that may belong to a marble (step 2)."""
    low = cloud[cloud[:, 2] <= MARBLE_TOP, :2]
    cup = cup_centre(cloud)
    return low if cup is None else low[np.linalg.norm(low - cup, axis=1) > CUP_CLEARANCE]


def locate_marbles(cloud: np.ndarray, count: int) -> np.ndarray:
    """`(N, 3)` world-frame cloud -> `(count, 2)` marble positions, densest first (step 3). With fewer clusters than
    `count` (every candidate used up), the last position found is repeated, or the workspace centre if none was."""
    if count < 1:
        raise ValueError(f"locate_marbles: count expected >= 1, got {count}")
    left, found = marble_candidates(np.asarray(cloud, np.float64)), []
    for _ in range(count):
        if len(left) == 0:
            found.append(found[-1] if found else (scene.WORKSPACE_LO[:2] + scene.WORKSPACE_HI[:2]) / 2)
            continue
        near = np.linalg.norm(left[:, None] - left[None], axis=-1) < NEIGHBOURHOOD  # (K, K)
        densest = int(near.sum(1).argmax())
        centre = left[near[densest]].mean(0)
        found.append(centre)
        left = left[np.linalg.norm(left - centre, axis=1) > SEPARATION]
    return np.stack(found)
