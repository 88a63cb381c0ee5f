"""How an episode's grasps went, for failure analysis: the furthest stage any grasp reached, and on what.

Stages, in order: the gripper never closed; it closed away from every object; it closed at an object but never
held it (a miss); it held an object but never raised it to the lift height; it lifted one. Objects are named by
their role in the task (`ObjectTask.role`: Phone's "the ringing phone" / "a silent phone"), so a Phone episode that
lifted nothing reads as "closed at the ringing phone, missed it" (a right choice not completed) or "held a silent
phone, never lifted it" (a wrong choice). The tracker only reads the simulator; it never changes an episode.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol

import numpy as np

from ppsmm.grasp_stages import CLOSED_AWAY, NEVER_CLOSED, STAGE_LABELS


class GraspedTask(Protocol):
    """What the tracker reads of a task (`tasks.objects.ObjectTask` has it all): its objects by name, the MuJoCo
    data, the gripper, the step count, and its judgements of an object."""

    objects: Mapping[str, Any]
    data: Any
    gripper: Any
    steps: int

    def is_held(self, obj: Any) -> bool: ...
    def lifted(self, obj: Any) -> bool: ...
    def footprint(self, obj: Any) -> float: ...
    def role(self, obj: Any) -> str: ...

REACH_XY = 0.01
"""a close counts as "at" an object when the grasp point is within the object's footprint radius plus this (m) of
its centre in xy (the phone's footprint is 4.2 cm: a grasp anywhere over its body)..."""
REACH_Z = 0.03
"""...and within this height (m) of its centre (the expert grasps 0-2 mm above it, GRASP_DZ)."""


@dataclass
class GraspTracker:
    """Fed once per control step (`update`) with the gripper command; `detail()` at the episode's end.

    Attributes: closes (how many times the command went from open to closed), first_close and closest_close
    (where the first one was, and the one nearest an object in xy: that object's role, whether it counts as at
    it, xy and z offsets in cm, the step, the grasp point in world cm), reached (object name -> furthest stage, 1-3).
    """

    closes: int = 0
    first_close: dict | None = None
    closest_close: dict | None = None
    reached: dict[str, int] = field(default_factory=dict)
    _last: tuple[int, str] | None = None  # (stage, object) of the furthest stage, the latest reaching it
    _closed: bool = False

    def update(self, task: GraspedTask, grip: float) -> None:
        """One control step done under gripper command `grip` (> 0: closing)."""
        closing = grip > 0.0
        if closing and not self._closed:
            self._on_close(task)
        self._closed = closing
        for name, obj in task.objects.items():
            if task.is_held(obj):
                self._reach(name, 3 if task.lifted(obj) else 2)

    def _on_close(self, task: GraspedTask) -> None:
        self.closes += 1
        ee = task.gripper.ee_pos(task.data)
        name, xy, dz = min(((n, *_offsets(ee, o.pos(task.data))) for n, o in task.objects.items()),
                           key=lambda entry: entry[1])
        at = xy < task.footprint(task.objects[name]) + REACH_XY and abs(dz) < REACH_Z
        event = {"nearest": task.role(task.objects[name]), "at": bool(at), "xy_cm": round(100 * xy, 1),
                 "dz_cm": round(100 * dz, 1), "step": task.steps, "ee_cm": [round(100 * float(v), 1) for v in ee]}
        self.first_close = self.first_close or event
        if self.closest_close is None or event["xy_cm"] < self.closest_close["xy_cm"]:
            self.closest_close = event
        if at:
            self._reach(name, 1)

    def _reach(self, name: str, stage: int) -> None:
        self.reached[name] = max(self.reached.get(name, 0), stage)
        if self._last is None or stage >= self._last[0]:
            self._last = (stage, name)

    def label(self, task: GraspedTask) -> str:
        """The furthest stage reached, on the object that reached it last (e.g. "held a silent phone, never
        lifted it")."""
        if self._last is None:
            return CLOSED_AWAY if self.closes else NEVER_CLOSED
        stage, name = self._last
        return STAGE_LABELS[stage - 1].format(role=task.role(task.objects[name]))

    def detail(self, task: GraspedTask) -> dict:
        """`{grasp: label, closes, first_close, closest_close}` (JSON-ready) for `info["detail"]` at the end."""
        return {"grasp": self.label(task), "closes": self.closes, "first_close": self.first_close,
                "closest_close": self.closest_close}


def _offsets(ee: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """(xy distance, height above) of the grasp point `ee` relative to an object centre, in metres."""
    return float(np.linalg.norm(ee[:2] - centre[:2])), float(ee[2] - centre[2])
