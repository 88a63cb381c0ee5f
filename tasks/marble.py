"""Marble: put every marble in the cup. The marbles wear the table's texture, so RGB barely shows them, while the
front point cloud does (docs/design.md sec. 2; paper App. "Cross-modality Steering").

Point cloud: linear depth of the front camera (same render pass as its RGB when `cloud_size == image_size`),
back-projected to the world frame, cropped to the workspace box starting `cloud_min_height` above the table top
(the table plane itself would swallow most of the samples), farthest-point sampled to exactly `num_points`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ppsmm.registry import TASKS
from ppsmm.specs import SensorSpec, SpecError
from tasks import scene
from tasks.tabletop import ObjectHandle, TableTopTask, TaskConfig
from tasks.expert import ScriptedExpert
from tasks.marble_cloud import locate_marbles
from tasks.objects import GRASP_DZ, MARBLE_RADIUS, ObjectTask, PickExpert
from tasks.pointcloud import crop_points, depth_to_world_points, farthest_point_sample, sample_draws
from tasks.render import Frame

MARBLE_COLORS = ("red", "blue", "yellow")
"""colours of the marbles when `camouflage=False` (a visible control condition)."""


@dataclass(frozen=True)
class MarbleConfig(TaskConfig):
    num_marbles: int = 2
    """1-3 marbles; all of them must end in the cup."""
    camouflage: bool = True
    """True: marbles carry the table's texture; False: coloured marbles."""
    num_points: int = 512
    cloud_size: int = 96
    """side of the depth image the cloud is computed from (equal to image_size: the RGB pass gives the depth).
    Measured on 30 seeds with 3 marbles, points within 2 cm of a marble: 64 px min 5 / mean 16, 96 px min 14 /
    mean 20, 128 px min 15 / mean 21; observation cost 3.2 / 4.5 / 9.2 ms. 96 px is the knee."""
    cloud_min_height: float = 0.004
    max_steps: int = 0
    """0: 40 + 70 per marble."""


@TASKS.register("marble")
class MarbleTask(ObjectTask):
    """Put the camouflaged marbles in the cup; sensors rgb/front, rgb/wrist, state/ee, pointcloud/front."""

    Config = MarbleConfig
    has_cup = True
    instruction = "put the marbles in the cup"
    marble_radius: ClassVar[float] = MARBLE_RADIUS
    # The geometric readout of the front cloud (`tasks.marble_cloud`); the point-cloud probe reaches it, and
    # `first_layouts`, through the registry (`TASKS.get("marble")`), as the audio studies reach Phone's.
    locate_marbles = staticmethod(locate_marbles)
    # What the point-cloud backbone's pretraining (`ppsmm.cloud_pretraining`) reads the same way: the cloud any
    # table-top task would give this sensor, and the table area the cloud covers.
    workspace_xy: ClassVar[tuple[tuple[float, float], ...]] = tuple(
        (float(lo), float(hi)) for lo, hi in zip(scene.WORKSPACE_LO[:2], scene.WORKSPACE_HI[:2]))

    @staticmethod
    def front_cloud(task: TableTopTask, num_points: int, cloud_size: int, min_height: float) -> np.ndarray:
        """(num_points, 3) float32: Marble's front cloud of `task`'s current scene (sampled with its sensor stream).
        `task` must render at `cloud_size` or more (its `render_size()`: the offscreen buffer), else the rig refuses."""
        depth = task.rig.render(task.data, "front", cloud_size, depth=True).depth
        return farthest_point_sample(workspace_points(task, depth, min_height), num_points, task.sensor_rng)

    def __init__(self, config: MarbleConfig | None = None):
        config = config if config is not None else self.Config()
        if not 1 <= config.num_marbles <= 3:
            raise SpecError(f"num_marbles must be in [1, 3], got {config.num_marbles}")
        super().__init__(config)
        self.instruction = "put the marble in the cup" if config.num_marbles == 1 else "put the marbles in the cup"

    @classmethod
    def specs_for(cls, config: MarbleConfig) -> dict[str, SensorSpec]:
        specs = super().specs_for(config)
        specs["pointcloud/front"] = SensorSpec("pointcloud", (config.num_points, 3), "float32", 15.0)
        return specs

    def default_max_steps(self) -> int:
        return 40 + 70 * self.config.num_marbles

    def object_list(self) -> list[tuple[str, str, str]]:
        return [(f"marble{i}", "marble", "marble_mat" if self.config.camouflage else f"marble{i}_mat")
                for i in range(self.config.num_marbles)]

    def material_list(self) -> str:
        if self.config.camouflage:
            return scene.material_xml("marble_mat", textured=True)
        return "".join(scene.material_xml(f"marble{i}_mat", scene.COLORS[c])
                       for i, c in enumerate(MARBLE_COLORS[: self.config.num_marbles]))

    def sample_layout(self, rng: np.random.Generator) -> None:
        self.place(rng, list(self.objects))

    def is_success(self) -> bool:
        return all(self.in_cup(m) for m in self.objects.values())

    def outcome(self) -> str:
        placed = len(self.objects) - len(self.remaining())
        return "success" if placed == len(self.objects) else f"{placed} of {len(self.objects)} marbles in the cup"

    def remaining(self) -> list[ObjectHandle]:
        return [m for m in self.objects.values() if not self.in_cup(m)]

    def perturb_target(self) -> ObjectHandle:
        held = [m for m in self.remaining() if self.is_held(m)]
        return (held or self.remaining() or list(self.objects.values()))[0]

    def privileged_state(self) -> dict[str, np.ndarray]:
        """What the point cloud encodes: the marbles' positions `(num_marbles, 3)` and the cup's floor `(3,)`."""
        marbles = np.stack([m.pos(self.data) for m in self.objects.values()]).astype(np.float32)
        return {"marbles": marbles, "cup": self.cup_center().astype(np.float32)}

    @classmethod
    def first_layouts(cls, seeds: list[int], **overrides) -> list[tuple[dict[str, np.ndarray], np.ndarray]]:
        """Each seed's first observation and its marbles' table positions `(num_marbles, 2)` in the task's order:
        `[(obs, marbles)]`, one entry per seed (the demos' initial states for their seeds), from one environment."""
        env = cls(cls.Config(**overrides))
        try:
            layouts = []
            for seed in seeds:
                obs, _ = env.reset(seed=int(seed))
                layouts.append((obs, env.privileged_state()["marbles"][:, :2].astype(np.float64)))
            return layouts
        finally:
            env.close()

    def expert(self, rng: np.random.Generator) -> ScriptedExpert:
        return PickExpert(rng, self.config.perturb_prob, _next_marble, lambda t: t.cup_center(), GRASP_DZ["marble"])

    # ---- point cloud ----------------------------------------------------------------------------------------
    def render_size(self) -> int:
        return max(self.config.image_size, self.config.cloud_size)

    def front_needs_depth(self) -> bool:
        return self.config.cloud_size == self.config.image_size

    def extra_observations(self, front: Frame) -> dict[str, np.ndarray]:
        depth = front.depth
        if depth is None:
            depth = self.rig.render(self.data, "front", self.config.cloud_size, depth=True).depth
        return {"pointcloud/front": self.point_cloud(depth)}

    def point_cloud(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) front depth -> (num_points, 3) float32 world-frame cloud of what stands on the table."""
        return farthest_point_sample(self._cropped(depth), self.config.num_points, self.sensor_rng)

    def _cropped(self, depth: np.ndarray) -> np.ndarray:
        return workspace_points(self, depth, self.config.cloud_min_height)

    def skip_observation(self) -> None:
        # The cloud's sample draws depend on how many points the crop keeps, so the depth is rendered and cropped;
        # the two RGB renders and the sampling itself are what a skipped step saves.
        depth = self.rig.render(self.data, "front", self.config.cloud_size, depth=True).depth
        sample_draws(len(self._cropped(depth)), self.config.num_points, self.sensor_rng)


def workspace_points(task: TableTopTask, depth: np.ndarray, min_height: float) -> np.ndarray:
    """(H, W) front depth of any table-top task -> (N, 3) world points inside the workspace from `min_height`
    above the table (or the table itself, when nothing stands on it in view). Marble's cloud before sampling; the
    point-cloud backbone's pretraining (`ppsmm.cloud_pretraining`) builds the suite's clouds with it."""
    cam = task.model.camera("front").id
    points = depth_to_world_points(depth, float(task.model.cam_fovy[cam]), task.data.cam_xpos[cam],
                                   task.data.cam_xmat[cam].reshape(3, 3), max_depth=5.0)
    lo = scene.WORKSPACE_LO + np.array([0.0, 0.0, min_height])
    cropped = crop_points(points, lo, scene.WORKSPACE_HI)
    if len(cropped) == 0:  # nothing stands on the table in view: fall back to the table surface itself
        cropped = crop_points(points, scene.WORKSPACE_LO - 0.01, scene.WORKSPACE_HI)
    return cropped


def _next_marble(task: MarbleTask) -> ObjectHandle:
    """The held marble, else the remaining marble nearest to the gripper."""
    remaining = task.remaining() or list(task.objects.values())
    held = [m for m in remaining if task.is_held(m)]
    if held:
        return held[0]
    ee = task.gripper.ee_pos(task.data)
    return min(remaining, key=lambda m: float(np.linalg.norm(m.pos(task.data)[:2] - ee[:2])))


def camouflage_contrast(task: ObjectTask, camera: str, obj: ObjectHandle, min_pixels: int = 3) -> float | None:
    """RGB contrast of `obj` against the table in `camera` at the task's image size, in table-noise units.

    max over channels of |mean object pixel - mean table pixel| / std of the table pixels; objects and table are
    segmented with MuJoCo's segmentation rendering. None when fewer than `min_pixels` object pixels are visible.
    docs/design.md sec. 2: ~0.4-1.3 under the ambient-dominated light, 2.5-7.5 under default light.
    """
    size = task.config.image_size
    rgb = task.rig.render(task.data, camera, size).rgb.astype(np.float64)
    seg = task.rig.render(task.data, camera, size, segmentation=True).segmentation
    table_id = task.model.geom("table").id
    table, marble = rgb[seg == table_id], rgb[np.isin(seg, list(obj.geoms))]
    if len(marble) < min_pixels:
        return None
    return float(np.max(np.abs(marble.mean(0) - table.mean(0)) / table.std(0)))


def points_near(cloud: np.ndarray, center: np.ndarray, radius: float, min_z: float) -> int:
    """Number of cloud points (N, 3) within `radius` of `center` (3,) and above `min_z`."""
    near = np.linalg.norm(cloud - center, axis=1) < radius
    return int(np.sum(near & (cloud[:, 2] > min_z)))
