"""MJCF builder of the bag world: table, bag body, two flex handles, head camera, hands.

The world is returned as a :class:`mujoco.MjSpec` so later code can compose it (attach
a robot MJCF with ``spec.worldbody.add_frame(...).attach_body(...)`` or
``spec.attach``) before compiling. World frame = robot base frame: x forward (towards
the table), y to the robot's left, z up.

Naming (used by the rest of ``dexknot.sim``): bag body ``bag``; handle flexes
``handle_left`` / ``handle_right`` whose vertex bodies are ``handle_left_<i>``
(i = 1..N-2; vertices 0 and N-1 are pinned to the bag body); hand mocap bodies
``hand_left`` / ``hand_right`` with ``connect`` equalities ``grasp_left`` /
``grasp_right`` (inactive at load); camera ``head``.

The bag body is rigid (a 2-D flex body costs ~10x); by default it is fixed to the
table (``physics.bag_joint = fixed``), because a free body coupled to the pinned
handle rods made stepping ~4x slower (1 300 vs 5 800 steps/s measured here).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config import SynthHandParams, SynthPhysicsParams, SynthWorldParams
from dexknot.sim.catalog import BagSpec

HANDLES = ("left", "right")


@dataclass(frozen=True)
class BagPose:
    """Bag placement on the table: centre (x, y) in metres and yaw in radians."""

    x: float
    y: float
    yaw: float

    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_axes(position: np.ndarray, lookat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, up and forward unit vectors of a camera at ``position`` looking at ``lookat`` (world z up)."""
    forward = np.asarray(lookat, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return right, up, forward


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _handle_xml(name: str, points: np.ndarray, bag: BagSpec, section: str, physics: SynthPhysicsParams,
                rgb: tuple[float, float, float]) -> str:
    n = len(points)
    elements = " ".join(f"{i} {i + 1}" for i in range(n - 1))
    h = bag.handle
    if section == "ribbon":
        sec = f'section="box" sectionsize="{h.ribbon_width / 2:.6g} {h.ribbon_thickness / 2:.6g}"'
        radius = ""
    else:
        sec = 'section="circle"'
        radius = f'radius="{h.rope_radius:.6g}"'
    return f"""
    <flexcomp name="{name}" type="direct" dim="1" point="{_fmt(points)}" element="{elements}"
              rgba="{_fmt(rgb)} 1" mass="{h.mass:.6g}" {radius}>
      <edge equality="true" solref="{physics.edge_timeconst:.6g} 1"/>
      <elasticity young="{h.young:.6g}" damping="{h.damping:.6g}" poisson="{physics.poisson:.6g}" {sec}/>
      <contact margin="{physics.contact_margin:.6g}" selfcollide="none" friction="{physics.friction:.6g}"/>
      <pin id="0 {n - 1}"/>
    </flexcomp>"""


def _hand_xml(name: str, approach: np.ndarray, hand: SynthHandParams, visible: bool) -> str:
    """A mocap hand whose pinch point is the body origin; geoms extend along ``approach``."""
    rgba = f"{_fmt(hand.skin_rgb)} 1"
    a = approach / np.linalg.norm(approach)
    side = np.cross(a, [0.0, 0.0, 1.0])
    side = side / (np.linalg.norm(side) + 1e-12)
    # Thumb and index fingertips meet at the pinch point; palm and forearm follow the approach.
    geoms = [
        ("capsule", f'fromto="{_fmt(0.012 * side)} {_fmt(0.055 * a + 0.025 * side)}" size="0.009"'),
        ("capsule", f'fromto="{_fmt(-0.012 * side)} {_fmt(0.05 * a - 0.03 * side)}" size="0.010"'),
        ("capsule", f'fromto="{_fmt(0.07 * a)} {_fmt(0.10 * a)}" size="0.03"'),
        ("capsule", f'fromto="{_fmt(0.14 * a)} {_fmt(0.40 * a)}" size="0.026"'),
    ]
    # An invisible hand has no geoms at all, so it appears in no render (RGB, depth or masks).
    body = "".join(f'<geom type="{t}" {attrs} rgba="{rgba}" contype="0" conaffinity="0" group="1" mass="0.1"/>'
                   for t, attrs in geoms) if visible else ""
    return f'<body name="{name}" mocap="true" pos="0 0 0">{body}</body>'


def build_world_spec(bag: BagSpec, curves: dict[str, np.ndarray], section: str, pose: BagPose,
                     physics: SynthPhysicsParams, world: SynthWorldParams, hand: SynthHandParams,
                     width: int, height: int, with_hands: bool = True) -> mujoco.MjSpec:
    """The bag world as an uncompiled spec.

    Args:
        bag: the catalog entry.
        curves: rest curves ``{"left": (N, 3), "right": (N, 3)}`` in the bag frame (m), outer pin first.
        section: ``rope`` or ``ribbon``.
        pose: bag placement on the table.
        width, height: camera resolution (px); focal lengths come from ``world.fx``/``world.fy``.
        with_hands: add the two mocap hands and their grasp equalities.
    """
    b = bag.body
    th = world.table_height
    sensor_w, sensor_h = width * 1e-5, height * 1e-5  # any physical size; only focal/sensor ratio matters
    cam_pos = np.asarray(world.camera_position, float)
    right, up, _ = camera_axes(cam_pos, np.asarray(world.camera_lookat, float))
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, np.array([0.0, 0.0, 1.0]), pose.yaw)
    tex = bag.texture_kind
    shape_geom = (f'<geom name="bag_body" type="box" size="{b.depth / 2:.6g} {b.width / 2:.6g} {b.height / 2:.6g}" '
                  f'pos="0 0 {b.height / 2:.6g}"' if b.shape == "box" else
                  f'<geom name="bag_body" type="ellipsoid" size="{b.depth / 2:.6g} {b.width / 2:.6g} {b.height / 2:.6g}" '
                  f'pos="0 0 {b.height / 2:.6g}"')
    joint = "<freejoint/>" if physics.bag_joint == "free" else ""
    handles = "".join(_handle_xml(f"handle_{name}", curves[name], bag, section, physics,
                                  bag.handle_rgb) for name in HANDLES)
    hands = ""
    equalities = ""
    if with_hands:
        for name, sgn in (("left", 1.0), ("right", -1.0)):
            # People stand across the table: hands come from behind the bag (+x), above and outside.
            approach = pose.rotation() @ np.array([0.8, 0.5 * sgn, 1.0])
            hands += _hand_xml(f"hand_{name}", approach, hand, hand.render)
            equalities += (f'<connect name="grasp_{name}" body1="handle_{name}_1" body2="hand_{name}" '
                           f'anchor="0 0 0" active="false" solref="{physics.grasp_timeconst:.6g} 1"/>')
    xml = f"""
<mujoco model="dexknot_bag_world">
  <compiler angle="radian"/>
  <!-- extent 1 makes the visual map's znear/zfar read in metres -->
  <statistic extent="1" center="{_fmt(world.camera_lookat)}"/>
  <option timestep="{physics.timestep:.6g}" integrator="discrete"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{width}" offheight="{height}"/>
    <map znear="{world.znear:.6g}" zfar="{world.zfar:.6g}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/>
  </visual>
  <asset>
    <texture name="bag_tex" type="cube" builtin="{tex}" width="256" height="256"
             rgb1="{_fmt(bag.body_rgb)}" rgb2="{_fmt(bag.body2_rgb)}"
             mark="random" random="{bag.texture_marks:.6g}" markrgb="{_fmt(bag.handle2_rgb)}"/>
    <material name="bag_mat" texture="bag_tex" texrepeat="{bag.texture_scale} {bag.texture_scale}"
              specular="0.1" shininess="0.1"/>
    <texture name="table_tex" type="2d" builtin="checker" width="512" height="512"
             rgb1="{_fmt(world.table_rgb)}" rgb2="{_fmt(np.asarray(world.table_rgb) * 0.85)}"
             mark="random" random="0.01" markrgb="0.3 0.25 0.2"/>
    <material name="table_mat" texture="table_tex" texrepeat="6 6" specular="0.05"/>
  </asset>
  <worldbody>
    <light name="ceiling" pos="{_fmt(cam_pos + np.array([0.4, 0.0, 1.2]))}" dir="0 0 -1" directional="true"
           diffuse="0.45 0.45 0.45" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.35 0.35 0.38 1"/>
    <geom name="table" type="box" size="{_fmt(world.table_half_size)} {th / 2:.6g}"
          pos="{_fmt(world.table_center)} {th / 2:.6g}" material="table_mat" friction="{physics.friction:.6g}"/>
    <camera name="head" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(right)} {_fmt(up)}" resolution="{width} {height}"
            focalpixel="{world.fx:.6g} {world.fy:.6g}" sensorsize="{sensor_w:.6g} {sensor_h:.6g}"/>
    <body name="bag" pos="{pose.x:.6g} {pose.y:.6g} {th:.6g}" quat="{_fmt(quat)}">
      {joint}
      {shape_geom} mass="{b.mass:.6g}" material="bag_mat" friction="{physics.friction:.6g}"/>
      {handles}
    </body>
    {hands}
  </worldbody>
  <equality>{equalities}</equality>
</mujoco>"""
    return mujoco.MjSpec.from_string(xml)
