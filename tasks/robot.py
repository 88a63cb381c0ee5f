"""The one robot of the family: a two-finger gripper on a mocap body, driven in end-effector space.

Action per control step, float32 (4,): `[dx, dy, dz, grip]`.
- `dx, dy, dz`: end-effector position delta in metres, each clipped to [-MAX_STEP, MAX_STEP] (2 cm a step at
  15 Hz = 0.3 m/s). The mocap target moves by the delta, linearly interpolated over the physics substeps so the
  gripper glides instead of jumping; the target is clipped to the workspace and to MAX_LEAD from the actual
  end effector, so pushing against the table cannot wind up a large weld force.
- `grip` in [-1 (open), +1 (closed)], mapped linearly onto the finger position-actuator targets.
The gripper body is welded to the mocap body and gravity-compensated (docs/design.md sec. 2); the fingers slide along
the world y axis, so objects are grasped across their y extent.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

CONTROL_HZ = 15.0
SUBSTEPS = 32
TIMESTEP = 1.0 / (CONTROL_HZ * SUBSTEPS)
"""2.08 ms: below half the 4 ms contact time constant (stable stiff contacts), 32 substeps make one 15 Hz step."""
MAX_STEP = 0.02
MAX_LEAD = 0.03
FINGER_OPEN = 0.034
"""finger travel when open: a 7 cm gap between the pads (a phone yawed by 0.2 rad spans 5.2 cm in y); wider
fingers would land on neighbouring objects."""
FINGER_CLOSED_TARGET = -0.012
"""closing targets beyond the joint limit, so a grasped object is squeezed with kp * (q - target) newtons."""
FINGER_PAD_GAP = 0.002
GRIPPER_HOME = np.array([0.0, 0.0, 0.20])
EE_MIN_Z = 0.004
"""the end-effector point sits 6 mm above the fingertips: below 4 mm they would press into the table."""
MIC_OFFSET_Y = 0.03
WRIST_CAMERA_POS = (0.05, 0.0, 0.06)
"""in front of the palm (which would otherwise fill the upper half of the view), looking down past the fingers."""


@dataclass(frozen=True)
class GripperXml:
    body: str
    equality: str
    actuator: str


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` (not straight down), world +z up in the image."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    forward = (target - pos) / np.linalg.norm(target - pos)
    x_axis = np.cross(forward, [0.0, 0.0, 1.0])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(-forward, x_axis)  # camera z is -forward, and y = z x x
    return " ".join(f"{v:.6f}" for v in (*x_axis, *y_axis))


def _finger(side: str, sign: int) -> str:
    y = sign * (FINGER_PAD_GAP / 2 + 0.006)
    return (f'<body name="finger_{side}" gravcomp="1">'
            f'<joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {FINGER_OPEN}" damping="6" '
            # Stiff limits: with the default soft ones (0.02 s) fingers snapping shut on nothing (an object
            # teleported out by a perturbation) overshot, passed through each other and locked crossed.
            f'solreflimit="0.004 1"/>'
            f'<geom name="finger_{side}" type="box" size="0.012 0.006 0.03" pos="0 {y} 0.024" mass="0.04" '
            f'material="gripper" condim="4" friction="1.5 0.02 0.002"/></body>')


def gripper_xml() -> GripperXml:
    """The mocap body, the gripper (palm, two fingers, wrist camera, two microphone sites) and its actuators.

    Gripper frame = world orientation; its origin is the end-effector point between the finger pads, 6 mm above
    the fingertips. Microphones sit on the palm 6 cm apart, pointing outward and 45 degrees down.
    """
    hx, hy, hz = GRIPPER_HOME
    wrist_axes = look_at_xyaxes(np.array(WRIST_CAMERA_POS), np.array([-0.02, 0.0, -0.03]))
    inv = 1.0 / np.sqrt(2.0)
    body = f"""
    <body name="mocap" mocap="true" pos="{hx} {hy} {hz}"/>
    <body name="gripper" pos="{hx} {hy} {hz}" gravcomp="1">
      <freejoint name="gripper_joint"/>
      <geom name="palm" type="box" size="0.016 0.064 0.01" pos="0 0 0.064" mass="0.3" material="gripper"/>
      <site name="ee" pos="0 0 0" size="0.004" rgba="1 0 0 0" group="5"/>
      <site name="mic_left" pos="0 {MIC_OFFSET_Y} 0.064" zaxis="0 {inv:.6f} {-inv:.6f}" size="0.004" group="5"/>
      <site name="mic_right" pos="0 {-MIC_OFFSET_Y} 0.064" zaxis="0 {-inv:.6f} {-inv:.6f}" size="0.004" group="5"/>
      <camera name="wrist" pos="{WRIST_CAMERA_POS[0]} 0 {WRIST_CAMERA_POS[2]}" xyaxes="{wrist_axes}" fovy="75"/>
      {_finger("left", 1)}
      {_finger("right", -1)}
    </body>"""
    # The fingers are coupled like a real parallel gripper's linkage: independent fingers let a wall pushed
    # against one finger slide it through the other (measured once in 100 pre-marble-cup episodes).
    equality = ('<weld body1="mocap" body2="gripper" solref="0.005 1"/>'
                '<joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0" solref="0.004 1"/>')
    actuator = "".join(
        f'<position name="finger_{s}" joint="finger_{s}" kp="300" ctrlrange="{FINGER_CLOSED_TARGET} {FINGER_OPEN}" '
        f'forcerange="-12 12"/>' for s in ("left", "right"))
    return GripperXml(body, equality, actuator)


class Gripper:
    """Ids and control of the gripper inside a compiled scene."""

    def __init__(self, model: mujoco.MjModel, workspace_lo: np.ndarray, workspace_hi: np.ndarray):
        name = lambda kind, n: mujoco.mj_name2id(model, kind, n)  # noqa: E731
        self.mocap_id = int(model.body_mocapid[name(mujoco.mjtObj.mjOBJ_BODY, "mocap")])
        self.body_id = name(mujoco.mjtObj.mjOBJ_BODY, "gripper")
        self.free_qpos = int(model.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, "gripper_joint")])
        self.free_qvel = int(model.jnt_dofadr[name(mujoco.mjtObj.mjOBJ_JOINT, "gripper_joint")])
        self.finger_qpos = [int(model.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")])
                            for s in ("left", "right")]
        self.finger_geoms = (name(mujoco.mjtObj.mjOBJ_GEOM, "finger_left"),
                             name(mujoco.mjtObj.mjOBJ_GEOM, "finger_right"))
        self.gripper_geoms = set(self.finger_geoms) | {name(mujoco.mjtObj.mjOBJ_GEOM, "palm")}
        self.ee_site = name(mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.mic_sites = [name(mujoco.mjtObj.mjOBJ_SITE, f"mic_{s}") for s in ("left", "right")]
        self.lo = np.maximum(workspace_lo, [-np.inf, -np.inf, EE_MIN_Z])
        self.hi = workspace_hi

    def reset(self, data: mujoco.MjData, pos: np.ndarray) -> None:
        """Put the gripper (and its mocap target) at `pos`, fingers open, at rest. Call mj_forward after."""
        data.mocap_pos[self.mocap_id] = pos
        data.mocap_quat[self.mocap_id] = (1.0, 0.0, 0.0, 0.0)
        data.qpos[self.free_qpos: self.free_qpos + 7] = (*pos, 1.0, 0.0, 0.0, 0.0)
        data.qvel[self.free_qvel: self.free_qvel + 6] = 0.0
        for adr in self.finger_qpos:
            data.qpos[adr] = FINGER_OPEN
        data.ctrl[:2] = FINGER_OPEN

    def step(self, model: mujoco.MjModel, data: mujoco.MjData, action: np.ndarray) -> None:
        """Advance one control step (SUBSTEPS physics steps) under `action` (4,) = [dx, dy, dz, grip]."""
        delta = np.clip(action[:3], -MAX_STEP, MAX_STEP)
        start = data.mocap_pos[self.mocap_id].copy()
        ee = self.ee_pos(data)
        target = np.clip(start + delta, self.lo, self.hi)
        target = np.clip(target, ee - MAX_LEAD, ee + MAX_LEAD)
        grip = float(np.clip(action[3], -1.0, 1.0))
        data.ctrl[:2] = FINGER_OPEN + (grip + 1.0) / 2.0 * (FINGER_CLOSED_TARGET - FINGER_OPEN)
        for i in range(1, SUBSTEPS + 1):
            data.mocap_pos[self.mocap_id] = start + (i / SUBSTEPS) * (target - start)
            mujoco.mj_step(model, data)

    def ee_pos(self, data: mujoco.MjData) -> np.ndarray:
        """(3,) world position of the end-effector point."""
        return data.site_xpos[self.ee_site].copy()

    def opening(self, data: mujoco.MjData) -> float:
        """Gap between the finger pads in metres (0.002 closed on nothing, 0.070 fully open)."""
        return float(sum(data.qpos[a] for a in self.finger_qpos) + FINGER_PAD_GAP)

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """`state/ee`: (4,) float32 = ee xyz (m) + finger gap (m)."""
        return np.append(self.ee_pos(data), self.opening(data)).astype(np.float32)

    def mics(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Microphone positions (2, 3) and unit axes (2, 3) in the world; row 0 is the left (+y) mic."""
        pos = np.stack([data.site_xpos[s] for s in self.mic_sites])
        axis = np.stack([data.site_xmat[s].reshape(3, 3)[:, 2] for s in self.mic_sites])
        return pos, axis

    def fingers_touching(self, data: mujoco.MjData, geom_ids: set[int]) -> tuple[bool, bool]:
        """Whether the left / right finger is in contact with any geom in `geom_ids`."""
        left = right = False
        for c in data.contact[: data.ncon]:
            pair = (int(c.geom1), int(c.geom2))
            for finger, other in (pair, pair[::-1]):
                if other in geom_ids:
                    left |= finger == self.finger_geoms[0]
                    right |= finger == self.finger_geoms[1]
        return left, right
