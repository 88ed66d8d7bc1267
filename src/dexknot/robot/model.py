"""The simulated robot: two RealMan RM75-6F arms with 6-actuator hand stand-ins.

Arm kinematics come from the standard DH table of the RM75-6F (reproduces RealMan's
public URDF, RM75/urdf/RM75-6F): ``alpha = [-90, 90, -90, 90, -90, 90, 0]`` deg,
``a = 0``, ``d = [0.2405, 0, 0.256, 0, 0.21, 0, 0.1725]`` m, zero joint offsets. Link
``i`` is a body whose frame is DH frame ``i-1`` turned by ``theta_i`` about its z axis
(the hinge); the fixed ``Tz(d_i) Rx(alpha_i)`` of the link is the next body's pose, so
the ``flange`` site (DH frame 7) matches :func:`dh_forward` exactly.

The hand is a stand-in for the PsiBot G0-R (no public model): a palm on the flange
with a thumb (yaw = opposition, flex) and four fingers (index, middle, ring, little),
each finger a proximal joint driven by a position actuator and a distal joint coupled
to it by a joint equality (``robot.distal_coupling``). Palm frame: z along the approach
(flange z), x across the fingers (index at +x), fingers flex towards +y. Sites
``index_tip`` and ``thumb_tip`` mark the pinch, ``pinch`` the point where they meet at
full pinch closure (the IK target of a grasp).

Collisions: only index-finger and thumb geoms collide, and only with the handle flexes
(finger ``contype`` 2, handle ``conaffinity`` gains bit 2): arm links are visual, so
the scripted expert and a policy are not blocked by the table or the bag body, while
a hook with a finger is real contact (mocap geoms would not collide with flexes; geoms
on real joints do).

Names: joints and actuators are ``<side>_arm_j1..7`` and ``<side>_hand_<finger>`` as in
:mod:`dexknot.core.joints`; bodies ``<side>_link1..7``, ``<side>_palm``; sites
``<side>_flange``, ``<side>_pinch``, ``<side>_index_tip``, ``<side>_thumb_tip``; grasp
welds ``<side>_grasp`` (inactive at load, see :mod:`dexknot.sim.grasp`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from dexknot.config import RobotParams
from dexknot.core.joints import (ARM_JOINTS, ARM_LIMITS, HAND_JOINTS, HAND_LIMITS, JOINT_NAMES, N_JOINTS, SIDES,
                                  joint_slice)

# Standard DH of the RM75-6F (DESIGN.md section 5; fixed hardware facts, not knobs).
DH_ALPHA = np.radians([-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0])
DH_D = np.array([0.2405, 0.0, 0.256, 0.0, 0.21, 0.0, 0.1725])
DH_A = np.zeros(7)

# Hand stand-in geometry (m): finger base offsets across the palm and segment lengths.
PALM_HALF = (0.042, 0.014, 0.045)
FINGER_X = {"index": 0.028, "middle": 0.009, "ring": -0.010, "little": -0.029}
FINGER_LENGTHS = {"index": (0.045, 0.035), "middle": (0.05, 0.037), "ring": (0.047, 0.035), "little": (0.038, 0.03)}
THUMB_LENGTHS = (0.04, 0.035)
FINGER_RADIUS = 0.008
COLLIDING_FINGERS = ("index", "thumb")
# Full pinch posture (rad) of thumb yaw, thumb flex, index: where the IK pinch point is defined.
PINCH_POSTURE = {"thumb_yaw": 0.4, "thumb_flex": 0.3, "index": 1.0}
_PINCH_INDEX = HAND_JOINTS.index("index")
_PINCH_THUMB_FLEX = HAND_JOINTS.index("thumb_flex")


def pinch_closure(command: np.ndarray, side: str) -> float:
    """Pinch closure of one hand from a (26,) joint command or state (rad): 0 open, 1 = tips meet (can exceed 1)."""
    hand = np.asarray(command)[joint_slice(side, "hand")]
    index, thumb = hand[_PINCH_INDEX] / PINCH_POSTURE["index"], hand[_PINCH_THUMB_FLEX] / PINCH_POSTURE["thumb_flex"]
    return float(min(index, thumb))


def hand_command(closure: float) -> np.ndarray:
    """(6,) hand joint command (rad) for a pinch closure in 0..1: thumb opposed, fingers curl with the index."""
    out = np.zeros(len(HAND_JOINTS))
    out[HAND_JOINTS.index("thumb_yaw")] = PINCH_POSTURE["thumb_yaw"]
    out[_PINCH_THUMB_FLEX] = closure * PINCH_POSTURE["thumb_flex"]
    for finger in ("index", "middle", "ring", "little"):
        out[HAND_JOINTS.index(finger)] = closure * PINCH_POSTURE["index"]
    return out


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """(4, 4) standard DH link transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def dh_forward(q: np.ndarray) -> np.ndarray:
    """(4, 4) flange pose in the arm base frame for arm joints ``q`` (7,) rad."""
    out = np.eye(4)
    for i in range(7):
        out = out @ dh_transform(float(q[i]), DH_D[i], DH_A[i], DH_ALPHA[i])
    return out


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _quat_rx(alpha: float) -> np.ndarray:
    return np.array([np.cos(alpha / 2.0), np.sin(alpha / 2.0), 0.0, 0.0])


def mount_pose(params: RobotParams, side: str) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and quaternion (4,) of one arm's base; the right arm mirrors the left in y."""
    pos = np.asarray(params.mount_position, float).copy()
    roll, pitch, yaw = np.radians(params.mount_rpy_deg)
    if side == "right":
        pos[1] = -pos[1]
        roll, yaw = -roll, -yaw
    quat = np.zeros(4)
    # Extrinsic x-y-z = intrinsic z-y'-x'': q = qz * qy * qx.
    qx, qy, qz = (np.array([np.cos(v / 2), *(np.sin(v / 2) * axis)]) for v, axis in
                  ((roll, np.array([1.0, 0, 0])), (pitch, np.array([0, 1.0, 0])), (yaw, np.array([0, 0, 1.0]))))
    tmp = np.zeros(4)
    mujoco.mju_mulQuat(tmp, qz, qy)
    mujoco.mju_mulQuat(quat, tmp, qx)
    return pos, quat


def _finger_xml(name: str, joint_name: str, base: np.ndarray, lengths: tuple[float, float], axis: str,
                params: RobotParams, limits: np.ndarray, direction: np.ndarray) -> str:
    """A two-segment finger along ``direction`` (palm frame); proximal joint ``hand_<joint_name>``."""
    direction = direction / np.linalg.norm(direction)
    l1, l2 = lengths
    # Only the pinch fingers collide: the other three curl along visually (each colliding capsule
    # against the handle rods costs physics time, ~5x slower stepping with all ten).
    contype = 2 if name in COLLIDING_FINGERS else 0
    geom = (f'contype="{contype}" conaffinity="0" condim="3" friction="1 0.01 0.001" '
            f'solref="{params.finger_contact_timeconst:.6g} 1" '
            f'rgba="{_fmt(params.hand_rgb)} 1" mass="0.02"')
    joint = f'damping="{params.hand_damping:.6g}" armature="{params.hand_armature:.6g}"'
    return f"""
      <body name="{name}_proximal" pos="{_fmt(base)}">
        <joint name="hand_{joint_name}" axis="{axis}" range="{limits[0]:.6g} {limits[1]:.6g}" {joint}/>
        <geom type="capsule" fromto="0 0 0 {_fmt(l1 * direction)}" size="{FINGER_RADIUS}" {geom}/>
        <body name="{name}_distal" pos="{_fmt(l1 * direction)}">
          <joint name="{name}_distal" axis="{axis}" range="{limits[0]:.6g} {limits[1] * 1.5:.6g}" {joint}/>
          <geom type="capsule" fromto="0 0 0 {_fmt(l2 * direction)}" size="{FINGER_RADIUS * 0.9:.6g}" {geom}/>
          <site name="{name}_tip" pos="{_fmt(l2 * direction)}" size="0.004"/>
        </body>
      </body>"""


def arm_xml(params: RobotParams) -> str:
    """MJCF of one arm with its hand, unprefixed names (the world attaches it twice with side prefixes)."""
    link_geom = f'contype="0" conaffinity="0" rgba="{_fmt(params.rgb)} 1"'
    joint = f'damping="{params.arm_damping:.6g}" armature="{params.arm_armature:.6g}"'
    r = params.link_radius
    bodies_open = ""
    for i in range(7):
        if i == 0:
            pose = 'pos="0 0 0"'
        else:
            pose = f'pos="0 0 {DH_D[i - 1]:.6g}" quat="{_fmt(_quat_rx(DH_ALPHA[i - 1]))}"'
        lo, hi = ARM_LIMITS[i]
        length = DH_D[i]
        shape = (f'<geom type="capsule" fromto="0 0 0 0 0 {length:.6g}" size="{r:.6g}" mass="1.0" {link_geom}/>'
                 if length > 0 else f'<geom type="sphere" size="{r * 1.1:.6g}" mass="0.8" {link_geom}/>')
        bodies_open += f"""
    <body name="link{i + 1}" {pose} gravcomp="1">
      <joint name="arm_{ARM_JOINTS[i]}" axis="0 0 1" range="{lo:.6g} {hi:.6g}" {joint}/>
      {shape}"""
    hand = _hand_xml(params)
    closing = "\n    </body>" * 7
    actuators = "".join(
        f'<position name="arm_{j}" joint="arm_{j}" kp="{params.arm_kp:.6g}" ctrlrange="{lo:.6g} {hi:.6g}"/>'
        for j, (lo, hi) in zip(ARM_JOINTS, ARM_LIMITS))
    actuators += "".join(
        f'<position name="hand_{j}" joint="hand_{j}" kp="{params.hand_kp:.6g}" ctrlrange="{lo:.6g} {hi:.6g}"/>'
        for j, (lo, hi) in zip(HAND_JOINTS, HAND_LIMITS))
    coupling = "".join(
        f'<joint joint1="{f}_distal" joint2="hand_{f if f != "thumb" else "thumb_flex"}" '
        f'polycoef="0 {params.distal_coupling:.6g} 0 0 0" solref="0.01 1"/>'
        for f in ("thumb", "index", "middle", "ring", "little"))
    return f"""
<mujoco model="rm75_6f_with_hand">
  <compiler angle="radian"/>
  <worldbody>
    <body name="base" pos="0 0 0">
      <geom type="cylinder" size="{r * 1.3:.6g} 0.03" pos="0 0 0.03" {link_geom} mass="1"/>{bodies_open}
      <site name="flange" pos="0 0 {DH_D[6]:.6g}" size="0.005"/>
      {hand}{closing}
    </body>
  </worldbody>
  <actuator>{actuators}</actuator>
  <equality>{coupling}</equality>
</mujoco>"""


def _hand_xml(params: RobotParams) -> str:
    """The hand stand-in mounted on the flange (inside link 7)."""
    px, py, pz = PALM_HALF
    flange = DH_D[6]
    fingers = ""
    for name, x in FINGER_X.items():
        fingers += _finger_xml(name, name, np.array([x, 0.0, 2 * pz]), FINGER_LENGTHS[name], "-1 0 0", params,
                               HAND_LIMITS[HAND_JOINTS.index(name)], np.array([0.0, 0.0, 1.0]))
    yaw_lo, yaw_hi = HAND_LIMITS[0]
    thumb = _finger_xml("thumb", "thumb_flex", np.zeros(3), THUMB_LENGTHS, "-0.55 -0.36 0.65", params, HAND_LIMITS[1],
                        np.array([1.0, 1.0, 1.4]))
    joint = f'damping="{params.hand_damping:.6g}" armature="{params.hand_armature:.6g}"'
    return f"""
      <body name="palm" pos="0 0 {flange:.6g}" gravcomp="1">
        <geom type="box" size="{px:.6g} {py:.6g} {pz:.6g}" pos="0 0 {pz:.6g}" contype="0" conaffinity="0"
              rgba="{_fmt(params.hand_rgb)} 1" mass="0.3"/>
        <site name="pinch" pos="0 0 0.12" size="0.006" rgba="1 0 0 0"/>{fingers}
        <body name="thumb_base" pos="{px * 0.8:.6g} {py:.6g} {1.4 * pz:.6g}">
          <joint name="hand_thumb_yaw" axis="0 0 1" range="{yaw_lo:.6g} {yaw_hi:.6g}" {joint}/>
          <geom type="sphere" size="{FINGER_RADIUS * 1.2:.6g}" contype="0" conaffinity="0"
                rgba="{_fmt(params.hand_rgb)} 1" mass="0.02"/>{thumb}
        </body>
      </body>"""


def attach_arms(spec: mujoco.MjSpec, params: RobotParams) -> None:
    """Attach both arms with their hands at their mount poses, names prefixed ``left_`` / ``right_``."""
    for side in SIDES:
        pos, quat = mount_pose(params, side)
        arm = mujoco.MjSpec.from_string(arm_xml(params))
        frame = spec.worldbody.add_frame(pos=pos, quat=quat)
        frame.attach_body(arm.body("base"), f"{side}_", "")


def add_robot(spec: mujoco.MjSpec, params: RobotParams) -> None:
    """Attach both arms to a world spec (from :func:`dexknot.sim.bag_model.build_world_spec`) in place.

    Also lets handle flexes collide with fingers (adds contact bit 2 to every flex) and adds one
    inactive grasp weld per hand, palm to a handle vertex (retargeted at grasp time).
    """
    attach_arms(spec, params)
    for flex in spec.flexes:
        flex.conaffinity = int(flex.conaffinity) | 2
    for side in SIDES:
        spec.add_equality(name=f"{side}_grasp", type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                          name1=f"{side}_palm", name2="handle_left_1", active=False,
                          solref=[params.grasp_timeconst, 1.0])


class RobotHandles:
    """Index maps of a compiled robot world: qpos/dof addresses and actuators in the 26-D order.

    Attributes:
        qpos_adr: (26,) qpos address of each joint of :data:`dexknot.core.joints.JOINT_NAMES`.
        dof_adr: (26,) dof address of each joint.
        actuator: (26,) actuator id of each joint.
    """

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.joint_id = np.array([model.joint(n).id for n in JOINT_NAMES])
        self.qpos_adr = model.jnt_qposadr[self.joint_id].copy()
        self.dof_adr = model.jnt_dofadr[self.joint_id].copy()
        self.actuator = np.array([model.actuator(n).id for n in JOINT_NAMES])
        self.site = {(side, s): model.site(f"{side}_{s}").id for side in SIDES
                     for s in ("flange", "pinch", "index_tip", "thumb_tip")}
        self.base_body = {side: model.body(f"{side}_base").id for side in SIDES}
        self.palm_body = {side: model.body(f"{side}_palm").id for side in SIDES}
        self.grasp_eq = {side: model.equality(f"{side}_grasp").id for side in SIDES}

    def qpos(self, data: mujoco.MjData) -> np.ndarray:
        """(26,) joint angles (rad) in the documented order."""
        return data.qpos[self.qpos_adr].copy()

    def set_qpos(self, data: mujoco.MjData, q: np.ndarray) -> None:
        """Set the 26 joints (and coupled distal joints follow at the next step)."""
        data.qpos[self.qpos_adr] = q

    def set_ctrl(self, data: mujoco.MjData, q: np.ndarray) -> None:
        """Position targets (26,) rad in the documented order."""
        data.ctrl[self.actuator] = q


# Joint signs that mirror a right-arm posture onto the left arm (mirror about the world xz plane).
MIRROR_SIGNS = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def home_posture(params: RobotParams) -> np.ndarray:
    """(26,) rest joint vector: arms at ``robot.home_posture`` (left mirrored), hands open."""
    q = np.zeros(N_JOINTS)
    right = np.asarray(params.home_posture, float)
    q[joint_slice("right", "arm")] = right
    q[joint_slice("left", "arm")] = right * MIRROR_SIGNS
    return q


def distal_joint(finger: str) -> str:
    """Name (without side) of the distal joint coupled to a hand actuator, or '' for the thumb yaw."""
    return "" if finger == "thumb_yaw" else f"{'thumb' if finger == 'thumb_flex' else finger}_distal"


def calibrate_pinch(model: mujoco.MjModel, params: RobotParams) -> np.ndarray:
    """Put each ``pinch`` site at the midpoint of the thumb and index tips in the full pinch posture.

    Returns the (3,) pinch offset in the palm frame (m); both hands are identical.
    """
    data = mujoco.MjData(model)
    for side in SIDES:
        for joint, value in PINCH_POSTURE.items():
            data.joint(f"{side}_hand_{joint}").qpos[0] = value
            if distal_joint(joint):
                data.joint(f"{side}_{distal_joint(joint)}").qpos[0] = params.distal_coupling * value
    mujoco.mj_kinematics(model, data)
    side = SIDES[0]
    mid = 0.5 * (data.site(f"{side}_index_tip").xpos + data.site(f"{side}_thumb_tip").xpos)
    palm = data.body(f"{side}_palm")
    local = palm.xmat.reshape(3, 3).T @ (mid - palm.xpos)
    for s in SIDES:
        model.site(f"{s}_pinch").pos[:] = local
    return local


class PosedArms:
    """The two arms alone (no world, no bag) posed at a 26-D joint state: forward kinematics.

    The robot's self-filter tests points against its geoms; the policy's pinch reading
    (:mod:`dexknot.training.pinch_reading`) reads its ``pinch`` sites, calibrated as in the world
    (:func:`calibrate_pinch`). Positions are in the base frame the keypoints use (the world frame of
    the simulation, where the arms are mounted by :func:`mount_pose`).
    """

    def __init__(self, params: RobotParams):
        spec = mujoco.MjSpec()
        attach_arms(spec, params)
        self.model = spec.compile()
        calibrate_pinch(self.model, params)
        self.data = mujoco.MjData(self.model)
        self.coupling = float(params.distal_coupling)
        model = self.model
        self.qpos_adr = np.array([model.jnt_qposadr[model.joint(n).id] for n in JOINT_NAMES])
        # Distal finger joints are not in the 26-D state: they follow their driver by the coupling.
        self.distal = [(model.jnt_qposadr[model.joint(f"{side}_{distal_joint(j)}").id],
                        JOINT_NAMES.index(f"{side}_hand_{j}"))
                       for side in SIDES for j in HAND_JOINTS if distal_joint(j)]
        self.pinch_site = {side: model.site(f"{side}_pinch").id for side in SIDES}

    def pose(self, state: np.ndarray) -> None:
        """Place the arms at ``state`` (26,) rad in the documented joint order."""
        state = np.asarray(state, float)
        if state.shape != (N_JOINTS,) or not np.isfinite(state).all():
            raise ValueError(f"posed arms: joint state must be finite ({N_JOINTS},) rad, got shape {state.shape}")
        self.data.qpos[self.qpos_adr] = state
        for adr, driver in self.distal:
            self.data.qpos[adr] = self.coupling * state[driver]
        mujoco.mj_kinematics(self.model, self.data)

    def pinch(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """``{side: (3,) m}``: each hand's pinch point at ``state`` (26,) rad, base frame."""
        self.pose(state)
        return {side: self.data.site_xpos[site].copy() for side, site in self.pinch_site.items()}
