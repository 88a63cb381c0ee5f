"""`ObjectTask`: a TableTopTask made of named free objects (marbles, blocks, phones, pucks) and an optional cup.

Geometry is shared by the pretraining suite and the target tasks, so the base learns the very shapes Marble and
Phone use: 3 cm marbles, 7.6 x 3.8 x 1.4 cm phones lying flat (grasped across their 3.8 cm width).
"""
from __future__ import annotations

from typing import Callable, ClassVar

import mujoco
import numpy as np

from tasks import scene
from tasks.tabletop import ObjectHandle, TableTopTask
from tasks.expert import PickSkill, ScriptedExpert
from tasks.grasps import GraspTracker
from tasks.layout import random_quat, sample_xy, yaw_quat

MARBLE_RADIUS = 0.015
BLOCK_HALF = 0.02
PHONE_HALF = (0.038, 0.019, 0.007)
PUCK_RADIUS, PUCK_HALF_HEIGHT = 0.025, 0.015
LIFT_HEIGHT = scene.TABLE_Z + 0.08
"""an object counts as lifted when its centre is this high while both fingers hold it."""
CUP_FOOTPRINT = (scene.CUP_INNER_HALF + 0.006) * np.sqrt(2.0)
OBJECT_GAP = 0.04
"""free space between footprints: the open fingers reach 4.7 cm from the grasp centre, so a neighbour closer than
that would sit under a fingertip (measured: a 2.5 cm gap made 1 in 20 grasps land on a distractor)."""
GRASP_DZ = {"marble": 0.0, "block": 0.0, "phone": 0.002, "puck": 0.0}
"""end-effector height above the object centre at the grasp (the phone: keep the fingertips off the table)."""


def object_xml(kind: str, name: str, material: str) -> str:
    """MJCF body of one object of `kind` (marble | block | phone | puck)."""
    if kind == "marble":
        return scene.sphere_body(name, MARBLE_RADIUS, material)
    if kind == "block":
        return scene.box_body(name, (BLOCK_HALF,) * 3, material, mass=0.06)
    if kind == "phone":
        return scene.box_body(name, PHONE_HALF, material, mass=0.12)
    if kind == "puck":
        return scene.cylinder_body(name, PUCK_RADIUS, PUCK_HALF_HEIGHT, material)
    raise ValueError(f"object kind must be marble, block, phone or puck, got {kind!r}")


class ObjectTask(TableTopTask):
    """Subclasses list their objects in `object_list()` and may set `has_cup`."""

    has_cup: ClassVar[bool] = False

    def __init__(self, config=None):
        super().__init__(config)
        self.objects = {name: ObjectHandle(self.model, name) for name, _, _ in self.object_list()}
        self.kinds = {name: kind for name, kind, _ in self.object_list()}
        self.cup_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "cup")

    def object_list(self) -> list[tuple[str, str, str]]:
        """(name, kind, material) of each object."""
        raise NotImplementedError

    def material_list(self) -> str:
        """`scene.material_xml` entries for the objects' materials."""
        raise NotImplementedError

    def build_bodies(self) -> tuple[str, str]:
        bodies = "".join(object_xml(kind, name, mat) for name, kind, mat in self.object_list())
        if self.has_cup:
            bodies += scene.cup_body()
        return bodies, self.material_list()

    # ---- how the episode goes (tasks.grasps) ----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.grasps = GraspTracker()
        return super().reset(seed=seed, options=options)

    def track(self) -> None:
        self.grasps.update(self, float(self.last_action[3]))

    def episode_detail(self) -> dict:
        return self.grasps.detail(self)

    def role(self, obj: ObjectHandle) -> str:
        """How failure analysis names `obj` (e.g. "a marble"); tasks whose objects differ in role refine it."""
        return f"a {self.kinds[obj.name]}"

    # ---- layout ---------------------------------------------------------------------------------------------
    def place(self, rng: np.random.Generator, names: list[str], max_yaw: float = 0.2) -> None:
        """Put the fixtures (`place_fixtures`) and then the named objects at non-overlapping random spots, at rest."""
        occupied = self.place_fixtures(rng)
        radii = [self.footprint(self.objects[n]) for n in names]
        for name, xy in zip(names, sample_xy(rng, radii, occupied, gap=OBJECT_GAP)):
            obj = self.objects[name]
            quat = random_quat(rng) if self.kinds[name] == "marble" else yaw_quat(rng.uniform(-max_yaw, max_yaw))
            obj.set_pose(self.data, np.array([*xy, self.rest_height(obj)]), quat)
        # Body positions (`xpos`) are stale until kinematics run; a layout that reads them next (the push goal
        # keeps its distance from the pucks) must see these poses, not the last episode's.
        mujoco.mj_kinematics(self.model, self.data)

    def place_fixtures(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        """Place what the objects are laid out around (the cup, if any); return its (xy, radius) footprints."""
        if not self.has_cup:
            return []
        cup_xy = sample_xy(rng, [CUP_FOOTPRINT])[0]
        self.model.body_pos[self.cup_id] = (*cup_xy, scene.TABLE_Z)
        return [(cup_xy, CUP_FOOTPRINT)]

    def set_rgb(self, name: str, rgb: tuple[float, float, float]) -> None:
        """Recolour an object's (own) material for this episode."""
        self.model.mat_rgba[self.objects[name].mat_id, :3] = rgb

    def footprint(self, obj: ObjectHandle) -> float:
        if self.kinds[obj.name] == "phone":
            return float(np.hypot(PHONE_HALF[0], PHONE_HALF[1]))
        return float(self.model.geom_rbound[obj.geom_id]) if self.kinds[obj.name] != "puck" else PUCK_RADIUS

    def occupied_footprints(self, exclude: ObjectHandle | None = None) -> list[tuple[np.ndarray, float]]:
        out = super().occupied_footprints(exclude)
        if self.has_cup:
            out.append((self.cup_center()[:2], CUP_FOOTPRINT))
        for obj in self.objects.values():
            if obj is not exclude:
                out.append((obj.pos(self.data)[:2], self.footprint(obj)))
        return out

    def drop_is_safe(self) -> bool:
        # A block dropped next to the cup leans on its wall, one dropped beside a distractor puts that neighbour
        # under a fingertip at the regrasp (measured: 4 of 130 pre-block-cup episodes lost so); there, displace.
        ee = self.gripper.ee_pos(self.data)[:2]
        others = self.occupied_footprints(exclude=self.perturb_target())[1:]  # [0] is the gripper itself
        return all(np.linalg.norm(ee - xy) > radius + 0.10 for xy, radius in others)  # 10 cm: it flies on a bit

    # ---- privileged state -----------------------------------------------------------------------------------
    def cup_center(self) -> np.ndarray:
        """(3,) centre of the cup's floor top."""
        return self.data.xpos[self.cup_id] + np.array([0.0, 0.0, 0.006])

    def in_cup(self, obj: ObjectHandle) -> bool:
        """Object centre inside the cup's inner walls and below the rim."""
        rel = obj.pos(self.data) - self.data.xpos[self.cup_id]
        return bool(np.all(np.abs(rel[:2]) < scene.CUP_INNER_HALF) and rel[2] < scene.CUP_HEIGHT)

    def lifted(self, obj: ObjectHandle) -> bool:
        return bool(obj.pos(self.data)[2] > LIFT_HEIGHT and self.is_held(obj))


class PickExpert(ScriptedExpert):
    """Pick `target(task)`; lift it (`goal` returns None) or drop it over `goal(task)` (xyz)."""

    def __init__(self, rng: np.random.Generator, perturb_prob: float,
                 target: Callable[[ObjectTask], ObjectHandle],
                 goal: Callable[[ObjectTask], np.ndarray | None], grasp_dz: float = 0.0):
        super().__init__(rng, perturb_prob)
        self.skill = PickSkill(rng, grasp_dz)
        self.target, self.goal = target, goal

    def plan(self, task: ObjectTask) -> tuple[np.ndarray, float]:
        return self.skill.plan(task, self.target(task), self.goal(task))
