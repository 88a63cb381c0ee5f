"""Headless camera rendering: RGB and linear depth from ONE render pass, optional segmentation.

`mujoco.Renderer` reads either colour or depth per `render()` call (two passes for RGB-D); here `mjr_render` runs
once and `mjr_readPixels` fetches both buffers (docs/design.md sec. 2: a whole env step with two RGB-D cameras
~4-9 ms). The GL context is created in the constructor, so in multiprocessing it must be built inside the child.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np


# The GL context is freed in `CameraRig.close()` only: its own __del__ can run at interpreter exit after the GL
# bindings are torn down (OSMesa then raises "'NoneType' object is not callable"), as mujoco.Renderer also avoids.
_OwnedGLContext = type("_OwnedGLContext", (mujoco.GLContext,), {"__del__": lambda self: None})


@dataclass
class Frame:
    """One camera image. rgb: (H, W, 3) uint8; depth: (H, W) float32 metres along the optical axis, or None;
    segmentation: (H, W) int32 geom id (-1 background), or None. Row 0 is the top of the image."""

    rgb: np.ndarray | None
    depth: np.ndarray | None = None
    segmentation: np.ndarray | None = None


class CameraRig:
    """Renders the named cameras of one model with a private EGL/OSMesa context (set MUJOCO_GL)."""

    def __init__(self, model: mujoco.MjModel, max_size: int):
        self._model = model
        self._gl = _OwnedGLContext(max_size, max_size)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=500)
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        extent = model.stat.extent
        self._near = np.float32(model.vis.map.znear * extent)
        self._far = np.float32(model.vis.map.zfar * extent)
        # The offscreen buffer is the model's `<global offwidth/offheight>` (the task's render_size()); a larger
        # read is not an error to OpenGL: the pixels outside it are left as they were (uninitialised memory).
        self.max_size = min(max_size, int(model.vis.global_.offwidth), int(model.vis.global_.offheight))

    def camera_id(self, name: str) -> int:
        cam = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam < 0:
            raise KeyError(f"camera {name!r} not in the model")
        return cam

    def render(self, data: mujoco.MjData, camera: str, size: int, depth: bool = False,
               segmentation: bool = False) -> Frame:
        """Render `camera` at (size, size). Segmentation replaces colour in that pass (flat id colours)."""
        if not 1 <= size <= self.max_size:
            raise ValueError(f"render size of camera {camera!r}: expected 1 to {self.max_size} (the offscreen "
                             f"buffer, the task's render_size()), got {size}")
        self._gl.make_current()
        self._camera.fixedcamid = self.camera_id(camera)
        mujoco.mjv_updateScene(self._model, data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = segmentation
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        rect = mujoco.MjrRect(0, 0, size, size)
        mujoco.mjr_render(rect, self._scene, self._con)
        rgb = np.empty((size, size, 3), dtype=np.uint8)
        zbuf = np.empty((size, size), dtype=np.float32) if depth else None
        mujoco.mjr_readPixels(rgb, zbuf, rect, self._con)
        frame = Frame(rgb=None if segmentation else np.flipud(rgb).copy())
        if depth:
            frame.depth = np.flipud(self._linear_depth(zbuf)).copy()
        if segmentation:
            frame.segmentation = np.flipud(self._decode_segmentation(rgb)).copy()
        return frame

    def _linear_depth(self, zbuf: np.ndarray) -> np.ndarray:
        """OpenGL depth buffer in [0, 1] (mjDEPTH_ZEROFAR map) -> metres, as mujoco.Renderer does."""
        near, far = self._near, self._far
        c_coef = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        d_coef = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        return (d_coef / (zbuf.astype(np.float64) + c_coef)).astype(np.float32)

    def _decode_segmentation(self, rgb: np.ndarray) -> np.ndarray:
        """Id-colour image -> geom id per pixel (-1 where no geom)."""
        seg = rgb[..., 0].astype(np.int64) + rgb[..., 1].astype(np.int64) * 256 + rgb[..., 2].astype(np.int64) * 65536
        lut = np.full(self._scene.ngeom + 2, -1, dtype=np.int32)
        for g in self._scene.geoms[: self._scene.ngeom]:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(seg, 0, len(lut) - 1)]

    def close(self) -> None:
        """Free the GL resources; the rig cannot render afterwards."""
        if self._gl is not None:
            self._gl.make_current()
            self._con.free()
            self._gl.free()
            self._gl = None
