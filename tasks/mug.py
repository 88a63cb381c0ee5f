"""Marble-mug: put the red marble in a mug, a free object made from a mesh file (`tasks.meshes`).

The mug is generated with trimesh (a revolved cup profile plus a half-ring handle), written once as an STL into the
mesh cache and then processed like any user's mesh file: closed-surface check, mass and inertia from a stoneware
density, and, because it is concave, CoACD's convex parts as its collision geoms. It stands free on the table, so a
careless carry knocks it about; the marbles are the suite's 3 cm spheres, the expert the suite's pick-and-drop.
"""
from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ppsmm.checkpoint import atomic_write_bytes
from ppsmm.registry import TASKS
from tasks import scene
from tasks.expert import ScriptedExpert
from tasks.layout import sample_xy, yaw_quat
from tasks.meshes import MeshObject, MeshOptions, mesh_cache_dir, mesh_object
from tasks.objects import GRASP_DZ, PickExpert
from tasks.suite import ColoredObjectTask, PretrainConfig
from tasks.tabletop import ObjectHandle

if TYPE_CHECKING:
    import trimesh


@dataclass(frozen=True)
class MugShape:
    """The generated mug's geometry (m). 16 sides: its parts fill 1.09-1.11 x its volume (32 sides: 1.13 x)."""

    outer_radius: float = 0.039
    wall: float = 0.004
    height: float = 0.055
    """below the cup's 5.5 cm, so the expert's release height (tasks.expert.SAFE_Z) clears the rim as well."""
    floor: float = 0.006
    sections: int = 16
    handle_radius: float = 0.018
    """radius of the handle's half-ring centre line, centred half way up the wall."""
    handle_half: float = 0.004
    """half side of the handle's square cross-section."""


MUG = MugShape()
MUG_OPTIONS = MeshOptions(density=2000.0, resolution=1000)
"""stoneware's density (~2000 kg/m^3): ~0.15 kg, heavy enough that a dropped marble does not tip it. CoACD's
sampling at 1000 instead of 2000: 22 parts filling 1.09 x the mesh's volume in 4.2 s of CPU, against 24 parts,
1.11 x and 5.6 s (measured on a loaded 2-core machine; the cache makes it a one-time cost)."""
MUG_RGB = (0.88, 0.86, 0.80)


def mug_mesh(shape: MugShape = MUG) -> "trimesh.Trimesh":
    """The mug as one closed mesh: axis along +z through the origin, bottom at z = 0, handle towards +x."""
    import trimesh

    r_out, r_in = shape.outer_radius, shape.outer_radius - shape.wall
    # Profile from the axis round the wall and back to the axis, so the revolved surface is closed.
    profile = [[0.0, 0.0], [r_out, 0.0], [r_out, shape.height], [r_in, shape.height], [r_in, shape.floor],
               [0.0, shape.floor]]
    body = trimesh.creation.revolve(profile, sections=shape.sections)
    # The handle's ends sink 1 mm into the wall's flat facet (at r_out cos(pi / sections)), so no gap shows.
    attach = r_out * np.cos(np.pi / shape.sections) - 0.001
    handle = _half_ring(attach, shape.height / 2, shape.handle_radius, shape.handle_half)
    return trimesh.util.concatenate([body, handle])


def _half_ring(x: float, z: float, radius: float, half: float, sections: int = 12) -> "trimesh.Trimesh":
    """A closed half-ring of square cross-section in the xz plane, centred at (x, 0, z), bulging towards +x."""
    import trimesh

    angles = np.linspace(-np.pi / 2, np.pi / 2, sections + 1)
    radial = np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], axis=1)  # (S+1, 3)
    centre = np.array([x, 0.0, z]) + radius * radial
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]  # (along the radial direction, along y)
    y = np.array([0.0, 1.0, 0.0])
    vertices = np.concatenate([centre + half * (a * radial + b * y) for a, b in corners], axis=0)
    ring = lambda k, i: k * (sections + 1) + i  # noqa: E731 (vertex of corner k at station i)
    faces = []
    for i in range(sections):
        for k in range(4):
            k1 = (k + 1) % 4
            faces += [[ring(k, i), ring(k1, i), ring(k1, i + 1)], [ring(k, i), ring(k1, i + 1), ring(k, i + 1)]]
    for i, flip in ((0, False), (sections, True)):  # end caps
        cap = [[ring(0, i), ring(2, i), ring(1, i)], [ring(0, i), ring(3, i), ring(2, i)]]
        faces += [f[::-1] for f in cap] if flip else cap
    mesh = trimesh.Trimesh(vertices, faces)
    trimesh.repair.fix_inversion(mesh)  # outward normals whatever the corner order
    return mesh


def mug_file(shape: MugShape = MUG, cache_dir: Path | None = None) -> Path:
    """The generated mug as a binary STL in the mesh cache, written once (atomically) per shape."""
    key = hashlib.sha256(json.dumps(asdict(shape), sort_keys=True).encode()).hexdigest()[:16]
    path = (cache_dir or mesh_cache_dir()) / "generated" / f"mug-{key}.stl"
    if not path.is_file():
        atomic_write_bytes(path, mug_mesh(shape).export(file_type="stl"))
    return path


@functools.lru_cache(maxsize=4)
def _mug_object(cache_dir: str) -> MeshObject:
    return mesh_object(mug_file(cache_dir=Path(cache_dir)), "mug", MUG_OPTIONS, Path(cache_dir))


def mug_object() -> MeshObject:
    """The processed mug (parts, mass, inertia), once a process and cache folder."""
    return _mug_object(str(mesh_cache_dir()))


@dataclass(frozen=True)
class MugConfig(PretrainConfig):
    """The suite's settings with one distractor marble and no self-perturbation (a target task, like Marble)."""

    color: str = "red"
    num_distractors: int = 1
    perturb_prob: float = 0.0
    max_steps: int = 120


@TASKS.register("marble-mug")
class MarbleMugTask(ColoredObjectTask):
    """Put the named marble in the free-standing mug (a mesh object: CoACD's convex parts collide)."""

    Config = MugConfig
    kind, verb = "marble", "put the {color} {kind} in the mug"
    instruction = "put the red marble in the mug"

    def __init__(self, config: MugConfig | None = None):
        super().__init__(config)
        self.mug = ObjectHandle(self.model, "mug")

    def build_bodies(self) -> tuple[str, str]:
        self.mug_object = mug_object()
        bodies, materials = super().build_bodies()
        return (bodies + self.mug_object.body_xml("mug_mat"),
                materials + scene.material_xml("mug_mat", MUG_RGB) + self.mug_object.asset_xml())

    def place_fixtures(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        """Stand the mug upright at a random spot and yaw, before the marbles are placed around it."""
        xy = sample_xy(rng, [self.mug_object.footprint])[0]
        self.mug.set_pose(self.data, np.array([*xy, scene.TABLE_Z]), yaw_quat(rng.uniform(-np.pi, np.pi)))
        return [(xy, self.mug_object.footprint)]

    def occupied_footprints(self, exclude: ObjectHandle | None = None) -> list[tuple[np.ndarray, float]]:
        return super().occupied_footprints(exclude) + [(self.mug.pos(self.data)[:2], self.mug_object.footprint)]

    def mug_frame(self, local: np.ndarray) -> np.ndarray:
        """(3,) world position of a point given relative to the mug's axis at its bottom, in the mug's axes."""
        axis = np.asarray(self.mug_object.file_origin)  # the generated mesh's origin is on the axis
        rot = self.data.xmat[self.mug.body_id].reshape(3, 3)
        return self.data.xpos[self.mug.body_id] + rot @ (axis + local)

    def mug_center(self) -> np.ndarray:
        """(3,) centre of the mug's floor top (the drop goal)."""
        return self.mug_frame(np.array([0.0, 0.0, MUG.floor]))

    def in_mug(self, obj: ObjectHandle) -> bool:
        """Object centre inside the mug's inner wall and below its rim (in the mug's own frame)."""
        rot = self.data.xmat[self.mug.body_id].reshape(3, 3)
        rel = rot.T @ (obj.pos(self.data) - self.mug_frame(np.zeros(3)))
        return bool(np.hypot(rel[0], rel[1]) < MUG.outer_radius - MUG.wall and 0.0 < rel[2] < MUG.height)

    def is_success(self) -> bool:
        return self.in_mug(self.objects["target"])

    def expert(self, rng: np.random.Generator) -> ScriptedExpert:
        return PickExpert(rng, self.config.perturb_prob, lambda t: t.objects["target"], lambda t: t.mug_center(),
                          GRASP_DZ["marble"])

    def privileged_state(self) -> dict[str, np.ndarray]:
        """The target marble's position `(3,)` and the mug floor's `(3,)`."""
        return {"target": self.objects["target"].pos(self.data).astype(np.float32),
                "mug": self.mug_center().astype(np.float32)}
