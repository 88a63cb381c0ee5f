"""Scripted experts: waypoint skills on privileged simulator state that replan every step.

Each episode draws its own style from the expert's generator: hover height, descent offset, speed, grasp
jitter, close duration, lift and release heights, plus N(0, 1 mm) action noise. A skill's phase is re-checked
against the simulator every step (e.g. "carry" falls back to "approach" when the object left the fingers), so
the experts recover from `task.perturb()` without being told it happened.
"""
from __future__ import annotations

import numpy as np

from tasks import scene
from tasks.tabletop import ObjectHandle, TableTopTask
from tasks.robot import FINGER_OPEN, MAX_STEP

SAFE_Z = scene.TABLE_Z + scene.CUP_HEIGHT + 0.045
"""end-effector height for long lateral moves: fingertips clear the cup rim by ~3.5 cm."""
OPEN, CLOSE = -1.0, 1.0


class ScriptedExpert:
    """`act(task) -> (4,) float32` action. Subclasses implement `plan(task) -> (target xyz (3,), grip)`."""

    def __init__(self, rng: np.random.Generator, perturb_prob: float = 0.0, noise_std: float = 0.001):
        self.rng = rng
        self.speed = rng.uniform(0.012, MAX_STEP)
        self.noise_std = noise_std
        self.perturb_at = int(rng.integers(6, 24)) if rng.random() < perturb_prob else None
        self.t = 0

    def act(self, task: TableTopTask) -> np.ndarray:
        if self.perturb_at is not None and self.t == self.perturb_at:
            task.perturb()
        self.t += 1
        target, grip = self.plan(task)
        delta = target - task.gripper.ee_pos(task.data)
        delta = np.clip(delta, -self.speed, self.speed) + self.rng.normal(0.0, self.noise_std, 3)
        return np.append(np.clip(delta, -MAX_STEP, MAX_STEP), grip).astype(np.float32)

    def plan(self, task: TableTopTask) -> tuple[np.ndarray, float]:
        raise NotImplementedError


class PickSkill:
    """Grasp one object from above, then either lift it (`goal=None`) or carry it over `goal` (xyz) and drop it.

    Phases: approach (open, above the object) -> descend -> close (a few steps) -> carry -> release -> approach.
    """

    def __init__(self, rng: np.random.Generator, grasp_dz: float = 0.0):
        self.hover = rng.uniform(0.06, 0.10)
        self.grasp_dz = grasp_dz + rng.uniform(-0.002, 0.002)
        self.jitter = rng.uniform(-0.003, 0.003, 2)
        self.close_steps = int(rng.integers(4, 7))
        self.lift_z = scene.TABLE_Z + rng.uniform(0.12, 0.16)
        self.release_z = SAFE_Z + rng.uniform(-0.01, 0.01)
        self.phase, self.count = "approach", 0

    def plan(self, task: TableTopTask, obj: ObjectHandle, goal: np.ndarray | None) -> tuple[np.ndarray, float]:
        ee = task.gripper.ee_pos(task.data)
        pos = obj.pos(task.data)
        held = task.is_held(obj)
        if self.phase == "carry" and not held:
            self.phase = "approach"
        if self.phase == "close" and np.linalg.norm(ee[:2] - pos[:2]) > 0.015:
            self.phase = "approach"  # the object was knocked away mid-grasp: never chase it at table height
        if self.phase == "close":
            return self._close(task, obj, pos)
        if self.phase == "carry":
            return self._carry(ee, goal)
        if self.phase == "release":
            return self._release(ee)
        return self._reach(task, ee, pos)

    def _reach(self, task: TableTopTask, ee: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, float]:
        grasp = np.array([*(pos[:2] + self.jitter), pos[2] + self.grasp_dz])
        xy_err = np.linalg.norm(ee[:2] - grasp[:2])
        if self.phase == "descend" and xy_err > 0.015:
            self.phase = "approach"
        if self.phase == "approach":
            hover = np.array([*grasp[:2], max(pos[2] + self.hover, scene.TABLE_Z + 0.07)])
            if xy_err > 0.03 and ee[2] < SAFE_Z - 0.02:  # low and far (after a failed grasp): straight up first
                hover = np.array([ee[0], ee[1], max(SAFE_Z, hover[2])])
            if xy_err < 0.006 and abs(ee[2] - hover[2]) < 0.02 and task.gripper.opening(task.data) > 1.6 * FINGER_OPEN:
                self.phase = "descend"
            return hover, OPEN
        if abs(ee[2] - grasp[2]) < 0.004:
            self.phase, self.count = "close", 0
        return grasp, OPEN

    def _close(self, task: TableTopTask, obj: ObjectHandle, pos: np.ndarray) -> tuple[np.ndarray, float]:
        self.count += 1
        if self.count >= self.close_steps:
            self.phase = "carry" if task.is_held(obj) else "approach"
        return np.array([*(pos[:2] + self.jitter), pos[2] + self.grasp_dz]), CLOSE

    def _carry(self, ee: np.ndarray, goal: np.ndarray | None) -> tuple[np.ndarray, float]:
        if goal is None:
            return np.array([ee[0], ee[1], self.lift_z]), CLOSE
        if ee[2] < self.release_z - 0.015 and np.linalg.norm(ee[:2] - goal[:2]) > 0.02:
            return np.array([ee[0], ee[1], self.release_z]), CLOSE  # lift clear before moving over the cup
        above = np.array([goal[0], goal[1], self.release_z])
        if np.linalg.norm(ee[:2] - goal[:2]) < 0.01 and abs(ee[2] - above[2]) < 0.015:
            self.phase, self.count = "release", 0
        return above, CLOSE

    def _release(self, ee: np.ndarray) -> tuple[np.ndarray, float]:
        self.count += 1
        if self.count >= 5:
            self.phase = "approach"
        return ee.copy(), OPEN


class PushSkill:
    """Push a puck along the line to a goal with the closed fingers, re-approaching from behind when it drifts."""

    def __init__(self, rng: np.random.Generator, puck_radius: float):
        self.push_z = scene.TABLE_Z + rng.uniform(0.010, 0.016)
        self.standoff = puck_radius + 0.012 + rng.uniform(0.012, 0.02)
        self.contact = puck_radius + 0.012
        self.phase = "approach"

    def plan(self, task: TableTopTask, obj: ObjectHandle, goal: np.ndarray) -> tuple[np.ndarray, float]:
        ee = task.gripper.ee_pos(task.data)
        puck = obj.pos(task.data)[:2]
        to_goal = goal[:2] - puck
        dist = np.linalg.norm(to_goal)
        direction = to_goal / max(dist, 1e-6)
        rel = ee[:2] - puck
        lateral = abs(rel[0] * direction[1] - rel[1] * direction[0])
        along = float(rel @ direction)
        if self.phase == "push" and (lateral > 0.012 or along > -self.contact + 0.01):
            self.phase = "approach"
        if self.phase == "push":
            step = min(0.02, 0.5 * dist + 0.004)
            return np.array([*(puck - direction * self.contact + direction * step), self.push_z]), CLOSE
        behind = puck - direction * self.standoff
        off = np.linalg.norm(ee[:2] - behind)
        travel_z = SAFE_Z - 0.03
        if off > 0.02 and ee[2] < travel_z - 0.02:
            return np.array([ee[0], ee[1], travel_z]), CLOSE  # rise first, never sweep through the puck
        if off > 0.015 or (off > 0.008 and ee[2] > travel_z - 0.01):  # hysteresis: start within 8 mm, keep 15
            return np.array([*behind, travel_z]), CLOSE
        if abs(ee[2] - self.push_z) < 0.004:
            self.phase = "push"
        return np.array([*behind, self.push_z]), CLOSE
