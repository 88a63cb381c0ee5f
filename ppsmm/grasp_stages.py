"""The grasp study's stage labels (`tasks.grasps.GraspTracker`), and their order for tables and figures.

Here, not in `tasks`, so that the report can order a recorded study without importing the simulator.
"""
from __future__ import annotations

NEVER_CLOSED = "never closed the gripper"
CLOSED_AWAY = "closed away from every object"
STAGE_LABELS = ("closed at {role}, missed it", "held {role}, never lifted it", "lifted {role}")
"""labels of the stages reached on an object (1: closed at it, 2: held it, 3: lifted it)."""


def stage_of(label: str) -> int | None:
    """How far a grasp label got: 0 never closed, 1 closed away, 2 closed at an object, 3 held it, 4 lifted it;
    None for a label that is not a grasp stage (e.g. "success")."""
    if label == NEVER_CLOSED:
        return 0
    if label == CLOSED_AWAY:
        return 1
    for stage, template in enumerate(STAGE_LABELS, start=2):
        head, tail = template.split("{role}")
        if label.startswith(head) and label.endswith(tail) and len(label) > len(head) + len(tail):
            return stage
    return None


def outcome_order(label: str) -> tuple:
    """Sort key for outcome columns: "success" first, then grasp stages from the furthest (lifted the wrong
    object) to the nearest (never closed), then any other label alphabetically."""
    stage = stage_of(label)
    return (label != "success", stage is None, -(stage or 0), label)
