"""The one table-top scene family every task shares: table, lighting, cameras, physics options, object bodies.

The MJCF is composed as a string (no asset files). Everything that makes the tasks look alike is fixed here, so a
base trained on the pretraining suite sees the same table and light on Marble and Phone (docs/design.md sec. 2):
- ambient-dominated headlight (ambient 0.85, diffuse 0.05, no specular): the measured setting under which a
  table-textured marble is within ~0.4-1.3 table-noise std of the table (default light gives 2.5-7.5);
- shadows and anti-aliasing off (`shadowsize=0 offsamples=0`: 44 ms -> ~1.4 ms a frame);
- elliptic friction cones, impratio 10 and stiff contacts, so the fingers hold 3 cm spheres.
"""
from __future__ import annotations

import numpy as np

from tasks.robot import GRIPPER_HOME, SUBSTEPS, TIMESTEP, gripper_xml, look_at_xyaxes

TABLE_Z = 0.0
"""height of the table top (the plane geom); every object rests on it."""
TABLE_HALF = (1.2, 1.0)
WORKSPACE_LO = np.array([-0.30, -0.25, TABLE_Z])
WORKSPACE_HI = np.array([0.30, 0.25, TABLE_Z + 0.30])
"""the box the gripper is clipped to and the point cloud is cropped to (metres, world frame)."""
TABLE_TEX_SIZE = 256
TABLE_TEX_METRES = 0.32
"""one texture tile covers 32 cm of table: 1.25 mm a texel, blobs of ~1-3 cm (larger than a 64 px pixel's
~8 mm footprint, so the noise survives mip-mapping and gives the table a real pixel std)."""
FRONT_CAMERA_POS = np.array([0.42, 0.0, 0.46])
FRONT_CAMERA_TARGET = np.array([-0.03, 0.0, 0.0])
FRONT_FOVY = 52.0
WRIST_FOVY = 75.0

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.10), "green": (0.12, 0.70, 0.20), "blue": (0.12, 0.25, 0.85),
    "yellow": (0.92, 0.80, 0.10), "purple": (0.55, 0.20, 0.70), "orange": (0.95, 0.50, 0.08),
    "white": (0.92, 0.92, 0.92), "black": (0.08, 0.08, 0.09),
}
"""named colours the pretraining instructions refer to (rgb in [0, 1])."""


def table_texture(size: int = TABLE_TEX_SIZE) -> np.ndarray:
    """The table's wood-like noise texture, identical in every task: (size, size, 3) uint8.

    Sum of three octaves of smooth value noise (periods of 64, 16 and 8 texels, i.e. 8, 2 and 1 cm) from a fixed
    generator; it tiles seamlessly because each octave's lattice wraps around.
    """
    rng = np.random.default_rng(20240611)
    noise = np.zeros((size, size))
    for period, weight in ((64, 0.5), (16, 0.35), (8, 0.15)):
        noise += weight * _value_noise(size, period, rng)
    noise = (noise - noise.mean()) / noise.std()
    base = np.array([0.58, 0.45, 0.32])
    tint = np.array([0.10, 0.085, 0.065])
    rgb = base + tint * noise[..., None]
    return np.clip(rgb * 255.0, 0, 255).astype(np.uint8)


def _value_noise(size: int, period: int, rng: np.random.Generator) -> np.ndarray:
    """Bicubic-smoothstep interpolation of a wrapping random lattice: (size, size) in [-1, 1]."""
    cells = size // period
    lattice = rng.uniform(-1.0, 1.0, (cells, cells))
    coord = np.arange(size) / period
    i0 = np.floor(coord).astype(int) % cells
    i1 = (i0 + 1) % cells
    f = coord - np.floor(coord)
    f = f * f * (3.0 - 2.0 * f)
    rows = lattice[i0] * (1 - f)[:, None] + lattice[i1] * f[:, None]  # (size, cells): interpolated along rows
    return rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]


def apply_table_texture(model: "mujoco.MjModel") -> None:  # noqa: F821 (mujoco imported by the caller)
    """Write `table_texture()` into the compiled model's `table` texture (before any renderer uploads it)."""
    import mujoco

    tex_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "table")
    adr, h, w = model.tex_adr[tex_id], model.tex_height[tex_id], model.tex_width[tex_id]
    model.tex_data[adr: adr + h * w * 3] = table_texture(w).reshape(-1)


def sphere_body(name: str, radius: float, material: str, mass: float = 0.02) -> str:
    """A free marble-like sphere. Rolling friction (condim 6) stops it rolling off the table after a drop."""
    return (f'<body name="{name}" pos="0 0 {radius}"><freejoint name="{name}_joint"/>'
            f'<geom name="{name}" type="sphere" size="{radius}" material="{material}" mass="{mass}" condim="6" '
            f'friction="1.0 0.01 0.002"/></body>')


def box_body(name: str, half: tuple[float, float, float], material: str, mass: float = 0.08) -> str:
    """A free box (block, phone). The geom is named like the body."""
    hx, hy, hz = half
    return (f'<body name="{name}" pos="0 0 {hz}"><freejoint name="{name}_joint"/>'
            f'<geom name="{name}" type="box" size="{hx} {hy} {hz}" material="{material}" mass="{mass}" '
            f'condim="4" friction="1.0 0.01 0.001"/></body>')


def cylinder_body(name: str, radius: float, half_height: float, material: str, mass: float = 0.06) -> str:
    """A free puck for pushing."""
    return (f'<body name="{name}" pos="0 0 {half_height}"><freejoint name="{name}_joint"/>'
            f'<geom name="{name}" type="cylinder" size="{radius} {half_height}" material="{material}" '
            f'mass="{mass}" condim="4" friction="0.5 0.01 0.001"/></body>')


CUP_INNER_HALF = 0.045
CUP_HEIGHT = 0.055
CUP_WALL = 0.006


def cup_body(name: str = "cup", material: str = "cup") -> str:
    """A static open cup made of five boxes (floor + 4 walls), so objects can fall in; a single mesh would be
    filled in by MuJoCo's convex hull (docs/design.md sec. 2). Its origin is the centre of the floor's bottom."""
    a, h, t = CUP_INNER_HALF, CUP_HEIGHT, CUP_WALL
    outer = a + t
    walls = [(f"{name}_floor", (0, 0, t / 2), (outer, outer, t / 2)),
             (f"{name}_wall_px", (a + t / 2, 0, h / 2), (t / 2, outer, h / 2)),
             (f"{name}_wall_nx", (-a - t / 2, 0, h / 2), (t / 2, outer, h / 2)),
             (f"{name}_wall_py", (0, a + t / 2, h / 2), (a, t / 2, h / 2)),
             (f"{name}_wall_ny", (0, -a - t / 2, h / 2), (a, t / 2, h / 2))]
    geoms = "".join(f'<geom name="{n}" type="box" pos="{p[0]} {p[1]} {p[2]}" size="{s[0]} {s[1]} {s[2]}" '
                    f'material="{material}"/>' for n, p, s in walls)
    return f'<body name="{name}" pos="0 0 {TABLE_Z}">{geoms}</body>'


def patch_geom(name: str, half: float, material: str) -> str:
    """A flat visual-only target square lying on the table (no collisions)."""
    return (f'<body name="{name}" pos="0 0 {TABLE_Z}"><geom name="{name}" type="box" size="{half} {half} 0.0008" '
            f'pos="0 0 0.0008" material="{material}" contype="0" conaffinity="0"/></body>')


def material_xml(name: str, rgb: tuple[float, float, float] | None = None, textured: bool = False) -> str:
    """A matte material: either the table's own texture (camouflage) or a flat colour.

    The camouflage wraps the whole texture tile once around the object (`texrepeat 1 1`, not the table's
    per-metre mapping): a sphere then averages many noise blobs and its mean colour is the table's mean.
    Measured on 20 random marble poses at 64 px: contrast 0.26 (front) / 0.45 (wrist) table-std, max 0.6 / 1.0;
    with the table's own per-metre mapping a marble shows one blob and reads 1.6 std (max 2.3).
    """
    common = 'specular="0" shininess="0" reflectance="0"'
    if textured:
        return f'<material name="{name}" texture="table" texrepeat="1 1" {common}/>'
    r, g, b = rgb if rgb is not None else (0.5, 0.5, 0.5)
    return f'<material name="{name}" rgba="{r} {g} {b} 1" {common}/>'


def scene_xml(bodies: str, materials: str, render_size: int) -> str:
    """The whole MJCF: physics options, light, table, front camera, gripper, then the task's bodies.

    Args:
        bodies: task bodies (`sphere_body`, `box_body`, `cup_body`, ...) concatenated.
        materials: `material_xml` entries the bodies refer to (the `table` and `cup` materials exist already).
        render_size: the largest image side any camera renders at (sizes the offscreen buffer).
    """
    gripper = gripper_xml()
    xyaxes = look_at_xyaxes(FRONT_CAMERA_POS, FRONT_CAMERA_TARGET)
    fx, fy, fz = FRONT_CAMERA_POS
    tex_repeat = 1.0 / TABLE_TEX_METRES
    return f"""<mujoco model="ppsmm_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP:.8f}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <size memory="8M"/>
  <visual>
    <global offwidth="{render_size}" offheight="{render_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.85 0.85 0.85" diffuse="0.05 0.05 0.05" specular="0 0 0"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="1.0 0.01 0.001"/>
  </default>
  <asset>
    <texture name="table" type="2d" builtin="flat" width="{TABLE_TEX_SIZE}" height="{TABLE_TEX_SIZE}"
             rgb1="0.58 0.45 0.32"/>
    <material name="table" texture="table" texuniform="true" texrepeat="{tex_repeat:.4f} {tex_repeat:.4f}"
              specular="0" shininess="0" reflectance="0"/>
    <material name="cup" rgba="0.92 0.92 0.95 1" specular="0" shininess="0" reflectance="0"/>
    <material name="gripper" rgba="0.25 0.27 0.30 1" specular="0" shininess="0" reflectance="0"/>
    {materials}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.05" pos="0 0 {TABLE_Z}"
          material="table"/>
    <camera name="front" pos="{fx} {fy} {fz}" xyaxes="{xyaxes}" fovy="{FRONT_FOVY}"/>
    {gripper.body}
    {bodies}
  </worldbody>
  <equality>{gripper.equality}</equality>
  <actuator>{gripper.actuator}</actuator>
</mujoco>"""


__all__ = ["COLORS", "CUP_HEIGHT", "CUP_INNER_HALF", "GRIPPER_HOME", "SUBSTEPS", "TABLE_Z", "WORKSPACE_HI",
           "WORKSPACE_LO", "apply_table_texture", "box_body", "cup_body", "cylinder_body", "material_xml",
           "patch_geom", "scene_xml", "sphere_body", "table_texture"]
