"""One manual-deformation video: a person's hands drag both handles of a bag.

The handles start in a sampled state of a deformation family (their rest shape); each
of two mocap hands grasps one handle vertex (a ``connect`` equality, exact for the
translation-only vertex bodies) and follows a smooth random motion (a sum of
sinusoids faded in over ``hand.ramp_time``), so the handles wander through nearby
shapes. Every frame is rendered (RGB with printed bands and keypoint markers drawn as
decoration, clean depth, label masks) and checked for instability: NaN, a dof faster
than ``physics.max_velocity``, or a handle whose length changed by more than
``max_handle_stretch`` raises :class:`SimulationUnstable` (the caller retries with a new
sub-seed). Nothing here writes files.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config import KnotParams, SynthParams
from dexknot.core.camera import Intrinsics
from dexknot.core.errors import DexKnotError
from dexknot.io.recording import Annotations, RecordingMeta
from dexknot.sim.bag_model import HANDLES, BagPose, build_world_spec
from dexknot.sim.camera import LABEL_BAG, LABEL_LEFT_HANDLE, LABEL_RIGHT_HANDLE, HeadCamera, camera_to_base, project
from dexknot.sim.catalog import BagSpec
from dexknot.sim.deformation import DeformationSample, handle_curves, sample_deformation
from dexknot.sim.depth_noise import apply_depth_noise, to_depth_units
from dexknot.sim.keypoints import keypoints_from_handles, polyline_length
from dexknot.sim.knot_check import close_through_rim, linking_number
from dexknot.sim.knot_tug import untied_violation

log = logging.getLogger(__name__)

KEYPOINT_LABELS = np.array([LABEL_LEFT_HANDLE] * 5 + [LABEL_RIGHT_HANDLE] * 5)
DEPTH_SCALE = 0.001  # metres per depth unit: millimetres, as a D435 writes
SOURCE = "synthetic:dexknot.sim"


class SimulationUnstable(DexKnotError, RuntimeError):
    """The physics of a video became unstable (NaN, exploding velocity, handle stretch)."""


@dataclass
class VideoResult:
    """A generated video, ready for :func:`dexknot.io.recording.write_folder_recording`.

    ``rgb`` (T, H, W, 3) uint8; ``depth`` (T, H, W) uint16 millimetres (with D435-like noise
    if enabled); ``ground_truth`` arrays with a leading T axis (see :func:`simulate_video`).
    """

    meta: RecordingMeta
    rgb: np.ndarray
    depth: np.ndarray
    annotations: Annotations
    ground_truth: dict[str, np.ndarray]
    sample: DeformationSample
    max_stretch: float


class _World:
    """A compiled bag world with handles to its flexes, hands and grasps."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)
        self.flex = {h: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"handle_{h}") for h in HANDLES}
        self.vert = {h: (int(model.flex_vertadr[f]), int(model.flex_vertnum[f])) for h, f in self.flex.items()}
        self.mocap = {h: int(model.body_mocapid[model.body(f"hand_{h}").id]) for h in HANDLES}
        self.grasp = {h: model.equality(f"grasp_{h}").id for h in HANDLES}

    def vertices(self, handle: str) -> np.ndarray:
        """(N, 3) world positions of a handle's vertices, outer pin first."""
        adr, num = self.vert[handle]
        return self.data.flexvert_xpos[adr:adr + num].copy()

    def attach(self, handle: str, vertex: int) -> np.ndarray:
        """Grasp vertex ``vertex`` (1..N-2) of ``handle``; the hand starts exactly on it. Returns its position."""
        m, d = self.model, self.data
        eq = self.grasp[handle]
        m.eq_obj1id[eq] = m.body(f"handle_{handle}_{vertex}").id
        # Anchor at the vertex origin and at the hand origin: no jump when the grasp activates.
        m.eq_data[eq, :6] = 0.0
        pos = self.vertices(handle)[vertex]
        d.mocap_pos[self.mocap[handle]] = pos
        d.eq_active[eq] = 1
        return pos


def _linking(world: _World, knot: KnotParams) -> float:
    """Linking number of the two rim-closed handle loops (0 in every physical state)."""
    loops = [close_through_rim(world.vertices(h), knot.rim_closure_depth) for h in HANDLES]
    return linking_number(*loops)


def _hand_motion(rng: np.random.Generator, params: SynthParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Amplitudes (3, K) m, frequencies (3, K) Hz and phases (3, K) rad of one hand's motion."""
    hp = params.hand
    k = hp.n_components
    freq = rng.uniform(hp.min_frequency, hp.max_frequency, size=(3, k))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(3, k))
    amp = hp.amplitude * rng.uniform(0.5, 1.0, size=(3, k)) / np.sqrt(k)
    return amp, freq, phase


def _offset(t: float, motion: tuple[np.ndarray, np.ndarray, np.ndarray], ramp_time: float) -> np.ndarray:
    amp, freq, phase = motion
    w = 1.0 if ramp_time <= 0 else min(t / ramp_time, 1.0)
    ramp = w * w * (3.0 - 2.0 * w)
    # Subtracting sin(phase) makes the offset start at zero: the hand starts on the grasped vertex.
    return ramp * (amp * (np.sin(2.0 * np.pi * freq * t + phase) - np.sin(phase))).sum(axis=1)


def limit_to_slack(target: np.ndarray, outer: np.ndarray, inner: np.ndarray, reach_outer: float,
                   reach_inner: float, iterations: int = 8) -> np.ndarray:
    """Keep a hand target where the grasped handle is not pulled taut.

    The grasped vertex lies ``reach_outer`` (arc length) from the outer pin and ``reach_inner``
    from the inner pin, so it can be at most that far from each: alternate projections onto
    the two balls find a point in their intersection (a real hand meets the same limit).
    """
    p = np.asarray(target, dtype=np.float64).copy()
    for _ in range(iterations):
        moved = False
        for centre, radius in ((outer, reach_outer), (inner, reach_inner)):
            offset = p - centre
            dist = float(np.linalg.norm(offset))
            if dist > radius:
                p = centre + offset * (radius / dist)
                moved = True
        if not moved:
            break
    return p


def _ribbon_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-segment tangent (S, 3) and in-plane width axis (S, 3) of a ribbon polyline.

    MuJoCo lays a box-section rod's width along the curve's principal normal (measured:
    a planar arch renders as a band in its own plane); straight stretches inherit the
    neighbouring normal.
    """
    seg = np.diff(points, axis=0)
    tangent = seg / np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
    normals = np.zeros_like(tangent)
    last = None
    for i in range(len(tangent)):
        a = tangent[max(i - 1, 0)]
        b = tangent[min(i + 1, len(tangent) - 1)]
        n = b - a
        n -= np.dot(n, tangent[i]) * tangent[i]
        norm = np.linalg.norm(n)
        if norm < 1e-6:
            n = last if last is not None else np.cross(tangent[i], [0.0, 0.0, 1.0])
            n = n - np.dot(n, tangent[i]) * tangent[i]
            norm = np.linalg.norm(n) + 1e-12
        n = n / norm
        if last is not None and np.dot(n, last) < 0:
            n = -n
        normals[i] = n
        last = n
    return tangent, normals


class _Decorator:
    """Draws printed bands along the handles and keypoint markers into the RGB scene."""

    def __init__(self, bag: BagSpec, section: str, params: SynthParams, markers: bool):
        self.bag = bag
        self.section = section
        self.n_bands = params.handle_bands
        self.markers = markers
        self.marker_radius = params.marker_radius_scale * bag.handle.rope_radius
        self.handles: dict[str, np.ndarray] = {}
        self.keypoints = np.zeros((0, 3))

    def _add(self, scene: mujoco.MjvScene) -> mujoco.MjvGeom | None:
        if scene.ngeom >= scene.maxgeom:
            return None
        geom = scene.geoms[scene.ngeom]
        scene.ngeom += 1
        return geom

    def __call__(self, scene: mujoco.MjvScene) -> None:
        h = self.bag.handle
        band_rgba = np.array([*self.bag.handle2_rgb, 1.0], dtype=np.float32)
        for verts in self.handles.values():
            n_seg = len(verts) - 1
            if self.n_bands > 0:
                # Bands on every other of 2 * n_bands equal stretches of the handle.
                stretch = n_seg / (2.0 * self.n_bands)
                chosen = sorted({int((2 * k + 0.5) * stretch) for k in range(self.n_bands)})
                if self.section == "ribbon":
                    tangent, width_axis = _ribbon_frames(verts)
                for s in chosen:
                    geom = self._add(scene)
                    if geom is None:
                        return
                    a, b = verts[s], verts[s + 1]
                    if self.section == "rope":
                        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3),
                                            np.eye(3).ravel(), band_rgba)
                        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, h.rope_radius * 1.15, a, b)
                    else:
                        t, w = tangent[s], width_axis[s]
                        mat = np.stack([t, w, np.cross(t, w)], axis=1)
                        size = np.array([0.5 * np.linalg.norm(b - a), 0.52 * h.ribbon_width,
                                         1.5 * h.ribbon_thickness])
                        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_BOX, size, 0.5 * (a + b),
                                            mat.ravel(), band_rgba)
                    geom.rgba[:] = band_rgba
        if self.markers:
            marker_rgba = np.array([*self.bag.marker_rgb, 1.0], dtype=np.float32)
            for p in self.keypoints:
                geom = self._add(scene)
                if geom is None:
                    return
                mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, self.marker_radius), p,
                                    np.eye(3).ravel(), marker_rgba)


def sample_pose(params: SynthParams, rng: np.random.Generator) -> BagPose:
    """Bag placement: nominal position plus uniform jitter, yaw jitter."""
    w = params.world
    jitter = rng.uniform(-w.bag_position_jitter, w.bag_position_jitter, size=2)
    yaw = np.radians(rng.uniform(-w.bag_yaw_jitter_deg, w.bag_yaw_jitter_deg))
    return BagPose(x=float(w.bag_position[0] + jitter[0]), y=float(w.bag_position[1] + jitter[1]), yaw=float(yaw))


def visibility(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, labels: np.ndarray, expected: np.ndarray,
               tolerance: float) -> np.ndarray:
    """Depth-test visibility of projected keypoints.

    Args:
        uv: (K, 2) pixels; z: (K,) planar depth (m); depth: (H, W) clean rendered depth (m, 0 = none);
        labels: (H, W) label mask; expected: (K,) label of each keypoint's handle.
    Returns:
        (K,) bool: inside the image, in front of the camera, nothing rendered more than
        ``tolerance`` in front of the point at its pixel, and the point's own handle rendered
        within one pixel of it (so a rod pressed into the body surface does not count).
    """
    h, w = depth.shape
    ui = np.rint(uv[:, 0]).astype(int)
    vi = np.rint(uv[:, 1]).astype(int)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (z > 0)
    out = np.zeros(len(uv), dtype=bool)
    for k in np.flatnonzero(inside):
        d = depth[vi[k], ui[k]]
        if d != 0 and d < z[k] - tolerance:
            continue
        window = labels[max(vi[k] - 1, 0):vi[k] + 2, max(ui[k] - 1, 0):ui[k] + 2]
        out[k] = bool((window == expected[k]).any())
    return out


def simulate_video(bag: BagSpec, deformation: str, params: SynthParams, seed: np.random.SeedSequence,
                   markers: bool, knot: KnotParams | None = None) -> VideoResult:
    """Simulate and render one video (one attempt).

    Args:
        bag: catalog entry.
        deformation: one of VC, HC, DC, TF, IF (must be allowed by the bag).
        params: the ``synth`` params.
        seed: this attempt's seed sequence (derived from the root seed, video id and attempt).
        markers: draw keypoint markers in RGB.
        knot: the ``knot`` params whose linking-number test refuses a linked start or a rope passing
            through during the video (default: their schema defaults).
    Returns:
        The video with ground truth ``keypoints_3d`` (T, 10, 3) float32 m (base frame),
        ``keypoints_2d`` (T, 10, 2) float32 px, ``visible`` (T, 10) bool, ``masks`` (T, H, W) uint8,
        ``depth_clean`` (T, H, W) uint16 mm, ``handle_vertices`` (T, 2, N, 3) float32 m,
        ``handle_stretch`` (T, 2) float32 (length / rest length - 1), ``hand_positions`` (T, 2, 3) m.
    Raises:
        SimulationUnstable: NaN, a dof faster than ``physics.max_velocity``, stretch above
            ``max_handle_stretch``, a settled start that is not untied (``synth.start``), or a rope
            passing through a rope, pin or the bag during the video.
    """
    rng = np.random.default_rng(seed)
    phys = params.physics
    sample = sample_deformation(params.deformation, deformation, rng)
    curves = handle_curves(bag, sample, phys.n_segments, phys.rim_clearance)
    pose = sample_pose(params, rng)
    spec = build_world_spec(bag, curves, sample.section, pose, phys, params.world, params.hand,
                            params.width, params.height)
    world = _World(spec.compile())
    m, d = world.model, world.data
    mujoco.mj_forward(m, d)
    rest = {hname: polyline_length(world.vertices(hname)) for hname in HANDLES}
    n_vert = world.vert["left"][1]
    lo, hi = params.hand.grasp_fraction
    motions = {}
    anchors = {}
    reach = {}
    for hname in HANDLES:
        vertex = int(np.clip(np.rint(rng.uniform(lo, hi) * (n_vert - 1)), 1, n_vert - 2))
        anchors[hname] = world.attach(hname, vertex)
        motions[hname] = _hand_motion(rng, params)
        verts0 = world.vertices(hname)
        keep = 1.0 - phys.taut_slack
        reach[hname] = (verts0[0], verts0[-1], keep * polyline_length(verts0[:vertex + 1]),
                        keep * polyline_length(verts0[vertex:]))
    noise_rng = np.random.default_rng(rng.integers(0, 2**63))
    camera = HeadCamera(m, "head", params.world.zfar)
    try:
        intr: Intrinsics = camera.intrinsics
        decorate = _Decorator(bag, sample.section, params, markers)
        steps_per_frame = max(1, int(round(1.0 / (params.fps * phys.timestep))))
        settle_steps = int(round(phys.settle_time / phys.timestep))
        for _ in range(settle_steps):
            mujoco.mj_step(m, d)
        knot = knot or KnotParams()
        reason = untied_violation(m, d, knot, params.start)
        if reason is not None:
            raise SimulationUnstable(f"start state not untied: {reason}")
        start_linking = _linking(world, knot)
        t_frames = params.frames_per_video
        shape_img = (t_frames, intr.height, intr.width)
        rgb = np.zeros((*shape_img, 3), dtype=np.uint8)
        depth_out = np.zeros(shape_img, dtype=np.uint16)
        depth_clean = np.zeros(shape_img, dtype=np.uint16)
        masks = np.zeros(shape_img, dtype=np.uint8)
        kp3 = np.zeros((t_frames, 10, 3), dtype=np.float32)
        kp2 = np.zeros((t_frames, 10, 2), dtype=np.float32)
        vis = np.zeros((t_frames, 10), dtype=bool)
        verts_out = np.zeros((t_frames, 2, n_vert, 3), dtype=np.float32)
        stretch_out = np.zeros((t_frames, 2), dtype=np.float32)
        hands_out = np.zeros((t_frames, 2, 3), dtype=np.float32)
        cam_to_base = None
        t_motion = 0.0
        for f in range(t_frames):
            if f > 0:
                for _ in range(steps_per_frame):
                    t_motion += phys.timestep
                    for hname in HANDLES:
                        target = anchors[hname] + _offset(t_motion, motions[hname], params.hand.ramp_time)
                        d.mocap_pos[world.mocap[hname]] = limit_to_slack(target, *reach[hname])
                    mujoco.mj_step(m, d)
            if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
                raise SimulationUnstable(f"NaN in the state at frame {f}")
            vmax = float(np.abs(d.qvel).max()) if m.nv else 0.0
            if vmax > phys.max_velocity:
                raise SimulationUnstable(f"velocity {vmax:.3g} > {phys.max_velocity} at frame {f}")
            handles = {hname: world.vertices(hname) for hname in HANDLES}
            linking = _linking(world, knot)
            if abs(linking - start_linking) > knot.link_threshold:
                raise SimulationUnstable(f"a rope passed through a rope, pin or the bag at frame {f} "
                                         f"(linking number {start_linking:+.2f} -> {linking:+.2f})")
            for i, hname in enumerate(HANDLES):
                stretch_out[f, i] = polyline_length(handles[hname]) / rest[hname] - 1.0
            worst = float(np.abs(stretch_out[f]).max())
            if worst > params.max_handle_stretch:
                raise SimulationUnstable(f"handle stretch {worst:.3f} > {params.max_handle_stretch} at frame {f}")
            keypoints = keypoints_from_handles(handles["left"], handles["right"])
            decorate.handles = handles
            decorate.keypoints = keypoints
            frame = camera.render(d, overlay=decorate)
            if cam_to_base is None:
                cam_to_base = camera_to_base(d, "head")
            uv, z = project(keypoints, intr, cam_to_base)
            rgb[f] = frame.rgb
            masks[f] = frame.labels
            depth_clean[f] = to_depth_units(frame.depth, DEPTH_SCALE)
            noisy = (apply_depth_noise(frame.depth, intr.fx, params.depth_noise, noise_rng)
                     if params.depth_noise.enabled else frame.depth)
            depth_out[f] = to_depth_units(noisy, DEPTH_SCALE)
            kp3[f] = keypoints
            kp2[f] = uv
            vis[f] = visibility(uv, z, frame.depth, frame.labels, KEYPOINT_LABELS, params.world.visibility_tolerance)
            verts_out[f, 0] = handles["left"]
            verts_out[f, 1] = handles["right"]
            hands_out[f] = [d.mocap_pos[world.mocap[hname]] for hname in HANDLES]
    finally:
        camera.close()
    ann_xy = kp2[0].astype(np.float64)
    if params.annotation_noise_px > 0:
        ann_xy = ann_xy + rng.normal(0.0, params.annotation_noise_px, size=ann_xy.shape)
    bag_pixels = np.argwhere((masks[0] >= LABEL_BAG) & (masks[0] <= LABEL_RIGHT_HANDLE))
    box = None
    if len(bag_pixels):
        (v0, u0), (v1, u1) = bag_pixels.min(axis=0), bag_pixels.max(axis=0)
        box = (float(u0), float(v0), float(u1), float(v1))
    meta = RecordingMeta(bag_id=bag.bag_id, deformation=deformation, fps=float(params.fps), intrinsics=intr,
                         depth_scale=DEPTH_SCALE, camera_to_base=cam_to_base, source=SOURCE)
    gt = {"keypoints_3d": kp3, "keypoints_2d": kp2, "visible": vis, "masks": masks, "depth_clean": depth_clean,
          "handle_vertices": verts_out, "handle_stretch": stretch_out, "hand_positions": hands_out}
    return VideoResult(meta=meta, rgb=rgb, depth=depth_out, annotations=Annotations(keypoints_xy=ann_xy, box=box),
                       ground_truth=gt, sample=sample, max_stretch=float(np.abs(stretch_out).max()))
