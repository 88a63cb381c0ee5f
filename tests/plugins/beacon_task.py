"""A task defined outside ppsmm, without MuJoCo (the README's "Adding a task" example): two pads that look alike,
one of them live; only the extra sensor `state/beacon` says which. `ppsmm collect --task beacon --plugin beacon_task`.

It emits the base's three sensors (two 64x64 cameras and the end-effector state), so the shipped base can act on
it, plus the one the base cannot see, as Phone's audio is.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppsmm import TASKS, ActionSpec, SensorSpec

PADS = np.array([[-0.1, 0.0], [0.1, 0.0]], np.float32)  # (x, y) of the two pads, metres
REACH = 0.03  # success: the gripper within 3 cm of the live pad, closed
STEP = 0.02  # the most the gripper moves per step, as on the table-top tasks


@dataclass(frozen=True)
class BeaconConfig:
    max_steps: int = 40
    image_size: int = 64


def _picture(size: int, points: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """(size, size, 3) uint8: a grey table with a 5-pixel square per point (x, y in [-0.2, 0.2] m)."""
    image = np.full((size, size, 3), 120, np.uint8)
    for (x, y), colour in zip(points, colours):
        col, row = (np.clip((np.array([x, -y]) + 0.2) / 0.4, 0, 1) * (size - 5)).astype(int)
        image[row:row + 5, col:col + 5] = colour
    return image


@TASKS.register("beacon")
class BeaconTask:
    """Reach the live one of two identical pads; which is live is heard only through `state/beacon`."""

    Config = BeaconConfig
    instruction = "go to the live pad"
    action_spec = ActionSpec()  # (dx, dy, dz, grip), 15-step chunks

    def __init__(self, config: BeaconConfig | None = None):
        self.config = config or BeaconConfig()
        self.sensor_specs = self.specs_for(self.config)
        self.max_steps = self.config.max_steps
        self.reset(seed=0)

    @classmethod
    def specs_for(cls, config: BeaconConfig) -> dict[str, SensorSpec]:
        s = config.image_size
        return {"rgb/front": SensorSpec("rgb", (s, s, 3), "uint8", 15.0),
                "rgb/wrist": SensorSpec("rgb", (s, s, 3), "uint8", 15.0),
                "state/ee": SensorSpec("state", (4,), "float32", 15.0),
                "state/beacon": SensorSpec("state", (2,), "float32", 15.0)}

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict]:
        rng = np.random.default_rng(seed)
        self.live, self.steps = int(rng.integers(2)), 0
        self.ee = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.15, -0.1), 0.1, 1.0], np.float32)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict]:
        action = np.asarray(action, np.float32)
        if action.shape != (self.action_spec.dim,):
            raise ValueError(f"action: expected shape ({self.action_spec.dim},), got {action.shape}")
        self.ee[:3] = self.ee[:3] + np.clip(action[:3], -STEP, STEP)
        self.ee[3] = 1.0 if action[3] > 0 else -1.0
        self.steps += 1
        success = bool(np.linalg.norm(self.ee[:2] - PADS[self.live]) < REACH and self.ee[3] < 0)
        truncated = self.steps >= self.max_steps and not success
        return self._obs(), float(success), success, truncated, {"success": success, "outcome": self.outcome()}

    def outcome(self) -> str:
        near = int(np.argmin(np.linalg.norm(PADS - self.ee[:2], axis=1)))
        return "success" if np.linalg.norm(self.ee[:2] - PADS[self.live]) < REACH and self.ee[3] < 0 else \
            ("wrong pad" if near != self.live else "short of the pad")

    def expert(self, rng: np.random.Generator) -> "BeaconExpert":
        return BeaconExpert(rng)

    def perturb(self) -> None:
        """Mid-rollout perturbation: the beacon moves to the other pad."""
        self.live = 1 - self.live

    def privileged(self) -> dict[str, np.ndarray]:
        return {"live_pad": PADS[self.live].copy()}

    def close(self) -> None:
        pass

    def _obs(self) -> dict[str, np.ndarray]:
        s, grey = self.config.image_size, np.array([200, 60, 60], np.uint8)
        points, colours = np.vstack([PADS, self.ee[None, :2]]), np.stack([grey, grey, np.array([20, 20, 200])])
        beacon = np.eye(2, dtype=np.float32)[self.live]
        return {"rgb/front": _picture(s, points, colours), "rgb/wrist": _picture(s, points - self.ee[:2], colours),
                "state/ee": self.ee.copy(), "state/beacon": beacon}


class BeaconExpert:
    """Flies to the live pad (read from the beacon, as a proxy must), then closes."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def act(self, task: BeaconTask) -> np.ndarray:
        target = PADS[int(np.argmax(task._obs()["state/beacon"]))]
        delta = target - task.ee[:2]
        grip = -1.0 if np.linalg.norm(delta) < REACH / 2 else 1.0
        noise = self.rng.normal(0, 0.001, 2)
        return np.array([*np.clip(delta + noise, -STEP, STEP), 0.0, grip], np.float32)
