"""Head camera: RGB, planar depth and segmentation rendering, intrinsics and extrinsics.

Conventions: intrinsics and ``camera_to_base`` are OpenCV (x right, y down, z forward;
pixel (u, v) with integer values at pixel centres). MuJoCo renders with the principal
point at the image centre in GL convention, i.e. cx = W/2 - 0.5 and cy = H/2 - 0.5 in
OpenCV pixel coordinates (checked by the tests: a projected point lands on the pixel it
is rendered at). Depth is planar z in metres; background (far plane) is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.core.camera import Intrinsics

# MuJoCo object type of flexes in segmentation renders (mjOBJ_FLEX).
OBJ_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
OBJ_FLEX = int(mujoco.mjtObj.mjOBJ_FLEX)

LABEL_BACKGROUND = 0
LABEL_BAG = 1
LABEL_LEFT_HANDLE = 2
LABEL_RIGHT_HANDLE = 3
LABEL_HAND = 4


def intrinsics_of(model: mujoco.MjModel, camera: str) -> Intrinsics:
    """OpenCV intrinsics of a MuJoCo camera defined with ``focalpixel``/``resolution``."""
    cid = model.camera(camera).id
    width, height = (int(v) for v in model.cam_resolution[cid])
    focal_x, focal_y = model.cam_intrinsic[cid, :2]
    sensor_x, sensor_y = model.cam_sensorsize[cid]
    if focal_x > 0 and sensor_x > 0:
        # Physical focal length (m) over sensor size (m) times resolution = focal length in pixels.
        fx = focal_x / sensor_x * width
        fy = focal_y / sensor_y * height
    else:
        fy = 0.5 * height / np.tan(np.radians(model.cam_fovy[cid]) / 2.0)
        fx = fy
    return Intrinsics(fx=float(fx), fy=float(fy), cx=width / 2.0 - 0.5, cy=height / 2.0 - 0.5,
                      width=width, height=height)


def camera_to_base(data: mujoco.MjData, camera: str) -> np.ndarray:
    """(4, 4) OpenCV camera -> world (robot base) transform, metres."""
    cam = data.camera(camera)
    rot_mj = cam.xmat.reshape(3, 3)
    # MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
    rot_cv = rot_mj @ np.diag([1.0, -1.0, -1.0])
    out = np.eye(4)
    out[:3, :3] = rot_cv
    out[:3, 3] = cam.xpos
    return out


def project(points_world: np.ndarray, intr: Intrinsics, cam_to_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to pixels.

    Args:
        points_world: (..., 3) metres.
    Returns:
        uv (..., 2) float pixels (OpenCV) and z (...) planar depth in metres.
    """
    base_to_cam = np.linalg.inv(cam_to_base)
    p = points_world @ base_to_cam[:3, :3].T + base_to_cam[:3, 3]
    z = p[..., 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    u = intr.fx * p[..., 0] / safe + intr.cx
    v = intr.fy * p[..., 1] / safe + intr.cy
    return np.stack([u, v], axis=-1), z


@dataclass
class Frame:
    """One rendered frame: rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = none), labels (H, W) uint8
    (None when the frame was rendered without labels)."""

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray | None


_GL_CONTEXTS: dict[tuple[int, int], "mujoco.GLContext"] = {}


def _gl_context(width: int, height: int) -> "mujoco.GLContext":
    """One offscreen GL context per process and size, reused across videos (creating one costs ~0.1 s)."""
    key = (width, height)
    if key not in _GL_CONTEXTS:
        _GL_CONTEXTS[key] = mujoco.GLContext(width, height)
    return _GL_CONTEXTS[key]


class HeadCamera:
    """Renders RGB, depth and (on request) label masks from one camera.

    With labels (:meth:`render` ``labels=True``, or an overlay) a frame takes two GL passes:
    pass 1 renders segmentation colours (flat, id-coloured) and reads the depth buffer of the
    same pass; pass 2 renders the lit RGB image with decorations. Without labels and overlay
    one lit pass gives both the RGB image and the depth buffer: the lit pass writes the same
    depth as the segmentation pass (the same geometry and projection; tests/sim/test_camera.py
    checks the two agree bitwise), at half the cost. Depth is converted from the reversed-z
    buffer to planar metres like ``mujoco.Renderer``.

    Args:
        model: compiled world (built by :func:`dexknot.sim.bag_model.build_world_spec`).
        camera: camera name.
        zfar: far clip (m); returns at or beyond it become 0.
        max_geoms: scene capacity (model geoms plus decorations).
    """

    def __init__(self, model: mujoco.MjModel, camera: str, zfar: float, max_geoms: int = 4000):
        self.model = model
        self.camera = camera
        self.intrinsics = intrinsics_of(model, camera)
        self.zfar = zfar
        w, h = self.intrinsics.width, self.intrinsics.height
        self._gl = _gl_context(w, h)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(model, maxgeom=max_geoms)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = model.camera(camera).id
        self._rect = mujoco.MjrRect(0, 0, w, h)
        self._seg = np.empty((h, w, 3), dtype=np.uint8)
        self._zbuf = np.empty((h, w), dtype=np.float32)
        self._rgb = np.empty((h, w, 3), dtype=np.uint8)
        self._label_of_geom = np.zeros(model.ngeom, dtype=np.uint8)
        bag_id = model.body("bag").id
        for g in range(model.ngeom):
            body = model.geom_bodyid[g]
            name = model.body(body).name
            if body == bag_id:
                self._label_of_geom[g] = LABEL_BAG
            elif name.startswith("hand_"):
                self._label_of_geom[g] = LABEL_HAND
        self._label_of_flex = np.zeros(model.nflex, dtype=np.uint8)
        for f in range(model.nflex):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_FLEX, f) or ""
            if name == "handle_left":
                self._label_of_flex[f] = LABEL_LEFT_HANDLE
            elif name == "handle_right":
                self._label_of_flex[f] = LABEL_RIGHT_HANDLE

    def close(self) -> None:
        self._ctx.free()

    def _planar_depth(self, zbuf: np.ndarray) -> np.ndarray:
        extent = self.model.stat.extent
        znear = np.float32(self.model.vis.map.znear * extent)
        zfar = np.float32(self.model.vis.map.zfar * extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        # Reversed-z projection, as in mujoco.Renderer.
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        depth = (d_coef / (zbuf.astype(np.float64) + c_coef)).astype(np.float32)
        depth[depth >= self.zfar * 0.999] = 0.0
        return depth

    def render(self, data: mujoco.MjData, overlay=None, labels: bool = True) -> Frame:
        """Render one frame.

        Args:
            overlay: optional callable ``(scene) -> None`` adding decoration geoms (markers, printed
                bands) to the scene for the RGB image only; depth and labels show the physical world.
            labels: whether to render the label masks (a segmentation pass); without them and
                without an overlay the frame is one lit pass (``Frame.labels`` None).
        """
        self._gl.make_current()
        scene = self.scene
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
        if not labels and overlay is None:
            mujoco.mjr_render(self._rect, scene, self._ctx)
            mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._ctx)
            # GL rows run bottom-up.
            return Frame(rgb=np.flipud(self._rgb).copy(), depth=np.flipud(self._planar_depth(self._zbuf)).copy(),
                         labels=None)
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        mujoco.mjr_render(self._rect, scene, self._ctx)
        mujoco.mjr_readPixels(self._seg, self._zbuf, self._rect, self._ctx)
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        depth = self._planar_depth(self._zbuf)
        label_image = self._labels(scene) if labels else None
        if overlay is not None:
            overlay(scene)
        mujoco.mjr_render(self._rect, scene, self._ctx)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._ctx)
        return Frame(rgb=np.flipud(self._rgb).copy(), depth=np.flipud(depth).copy(),
                     labels=None if label_image is None else np.flipud(label_image).copy())

    def _labels(self, scene: mujoco.MjvScene) -> np.ndarray:
        """(H, W) uint8 labels (GL row order) of the segmentation pass just read into ``self._seg``."""
        segid = (self._seg[..., 0].astype(np.int32) | (self._seg[..., 1].astype(np.int32) << 8)
                 | (self._seg[..., 2].astype(np.int32) << 16))
        ngeom = scene.ngeom
        # Segment id k + 1 is scene geom k; 0 is background.
        table = np.zeros(ngeom + 1, dtype=np.uint8)
        for k in range(ngeom):
            g = scene.geoms[k]
            if g.segid < 0:
                continue
            if g.objtype == OBJ_GEOM and 0 <= g.objid < len(self._label_of_geom):
                table[g.segid + 1] = self._label_of_geom[g.objid]
            elif g.objtype == OBJ_FLEX and 0 <= g.objid < len(self._label_of_flex):
                table[g.segid + 1] = self._label_of_flex[g.objid]
        return table[np.clip(segid, 0, ngeom)]
