"""Inverse kinematics of one 7-DoF arm: damped least squares on MuJoCo site Jacobians.

Each iteration solves ``dq = J^T (J J^T + lambda^2 I)^-1 e`` for the stacked position
error (m) and the weighted orientation error (axis-angle, rad x ``rotation_weight``) of
a site, clips the step, and clamps the joints to their limits. Runs on a private
``MjData`` so the simulation state is never touched. Measured here: a 7-DoF reach to
< 1 mm in 9-27 iterations of ~0.05 ms (DESIGN.md section 5).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config import RobotParams
from dexknot.core.joints import ARM_LIMITS


@dataclass(frozen=True)
class IKResult:
    """A solve: ``q`` (7,) rad, final position error (m), orientation error (rad), iterations used."""

    q: np.ndarray
    position_error: float
    rotation_error: float
    iterations: int


def rotation_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3,) axis-angle (rad, world frame) rotating ``current`` (3, 3) onto ``target`` (3, 3)."""
    q_cur, q_tgt, q_err = np.zeros(4), np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(q_cur, np.ascontiguousarray(current).ravel())
    mujoco.mju_mat2Quat(q_tgt, np.ascontiguousarray(target).ravel())
    q_inv = np.zeros(4)
    mujoco.mju_negQuat(q_inv, q_cur)
    mujoco.mju_mulQuat(q_err, q_tgt, q_inv)
    out = np.zeros(3)
    mujoco.mju_quat2Vel(out, q_err, 1.0)
    return out


class ArmIK:
    """IK of one arm's site.

    Args:
        model: compiled robot world.
        joint_names: the arm's 7 joint names, j1..j7.
        site: name of the controlled site (e.g. ``right_pinch``).
        params: ``robot`` params (damping, iterations, tolerance, rotation weight, step).
    """

    def __init__(self, model: mujoco.MjModel, joint_names: list[str], site: str, params: RobotParams):
        self.model = model
        self.data = mujoco.MjData(model)
        jids = [model.joint(n).id for n in joint_names]
        self.qpos_adr = model.jnt_qposadr[jids]
        self.dof_adr = model.jnt_dofadr[jids]
        self.site = model.site(site).id
        self.params = params
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position (3,) and rotation (3, 3) in the world for arm joints ``q`` (7,)."""
        self.data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def solve(self, target_pos: np.ndarray, target_rot: np.ndarray | None, q_init: np.ndarray,
              sim_qpos: np.ndarray | None = None, q_rest: np.ndarray | None = None) -> IKResult:
        """Joint angles that put the site at ``target_pos`` (3,) m with rotation ``target_rot`` (3, 3) or any.

        Args:
            q_init: (7,) start (rad), usually the current arm joints (keeps solutions continuous).
            sim_qpos: full qpos of the simulation (the rest of the world; only arm joints change).
            q_rest: (7,) preferred posture; the redundant (null-space) motion pulls towards it with
                gain ``robot.ik_posture_gain``, which keeps the elbow where the rest posture has it.
                A solve that ends more than ``robot.ik_restart_error`` off is run again for the
                position alone, from ``q_init`` and then from ``q_rest``, and the closest is
                returned: the orientation term can pin joints at their limits (measured: the left
                arm jammed 11 cm off a grasp target that it reaches to 2 mm without it).
        """
        if sim_qpos is not None:
            self.data.qpos[:] = sim_qpos
        result = self._solve_from(target_pos, target_rot, q_init, q_rest)
        for start in (q_init, q_rest):
            if result.position_error <= self.params.ik_restart_error or start is None or target_rot is None:
                break
            restart = self._solve_from(target_pos, None, start, q_rest)
            if restart.position_error < result.position_error:
                result = restart
        return result

    def _solve_from(self, target_pos: np.ndarray, target_rot: np.ndarray | None, q_init: np.ndarray,
                    q_rest: np.ndarray | None) -> IKResult:
        """Damped-least-squares iterations from ``q_init`` (the rest of ``self.data.qpos`` as set)."""
        p = self.params
        q = np.clip(np.asarray(q_init, float).copy(), ARM_LIMITS[:, 0], ARM_LIMITS[:, 1])
        w = p.ik_rotation_weight
        pos_err = rot_err = np.inf
        it = 0
        for it in range(1, p.ik_max_iterations + 1):
            pos, rot = self.forward(q)
            e_pos = target_pos - pos
            pos_err = float(np.linalg.norm(e_pos))
            if target_rot is not None:
                e_rot = rotation_error(rot, target_rot)
                rot_err = float(np.linalg.norm(e_rot))
            else:
                e_rot, rot_err = np.zeros(3), 0.0
            if pos_err < p.ik_tolerance and rot_err < p.ik_rotation_tolerance:
                break
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
            jac_p = self._jacp[:, self.dof_adr]
            if target_rot is not None:
                jac = np.vstack([jac_p, w * self._jacr[:, self.dof_adr]])
                err = np.concatenate([e_pos, w * e_rot])
            else:
                jac, err = jac_p, e_pos
            lam2 = p.ik_damping ** 2
            jac_pinv = jac.T @ np.linalg.inv(jac @ jac.T + lam2 * np.eye(len(err)))
            dq = jac_pinv @ err
            if q_rest is not None and p.ik_posture_gain > 0:
                dq += (np.eye(len(q)) - jac_pinv @ jac) @ (p.ik_posture_gain * (q_rest - q))
            step = float(np.abs(dq).max())
            if step > p.ik_max_step:
                dq *= p.ik_max_step / step
            q = np.clip(q + dq, ARM_LIMITS[:, 0], ARM_LIMITS[:, 1])
        pos, rot = self.forward(q)
        pos_err = float(np.linalg.norm(target_pos - pos))
        rot_err = float(np.linalg.norm(rotation_error(rot, target_rot))) if target_rot is not None else 0.0
        return IKResult(q=q, position_error=pos_err, rotation_error=rot_err, iterations=it)
