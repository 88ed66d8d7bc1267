"""Pinch grasps: an index-thumb pinch closing near a handle vertex welds it to the palm.

A grasp is a ``weld`` equality ``<side>_grasp`` (palm = body1, handle vertex = body2),
inactive at load. When a hand's pinch closure (the smaller of its index and thumb-flex
commands as a fraction of the full pinch posture, where the two tips meet) rises to ``robot.grasp_close`` and a handle
vertex (pins excluded) lies within ``robot.grasp_radius`` of the ``pinch`` site, the
weld is retargeted to that vertex with the *current* relative pose written into
``eq_data`` before it is activated, so the handle does not jump (without it the rope
jumps ~26 mm, DESIGN.md). Closure falling below ``robot.grasp_open`` releases it.
Hooking without full closure is plain finger contact, not a weld.

A commander may name the handle a hand means to pinch (:meth:`GraspController.intend`):
the closing pinch then takes the nearest vertex *of that handle* within the same radius,
as a person pinching one rope of two that both lie between the fingers (the scripted
expert does; without an intent, e.g. a learned policy, the nearest vertex of either
handle is taken). Neither the radius nor the closure threshold changes.

The controller keeps a log of what the hands did (:class:`GraspEvent`: each weld, release and
pinch that closed on nothing), which the evaluation reports per trial: which handle each hand
took, and when, is the first thing to read when a learned policy fails where the expert knots.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config import RobotParams
from dexknot.core.joints import SIDES
from dexknot.robot.model import pinch_closure
from dexknot.sim.bag_model import HANDLES

@dataclass(frozen=True)
class Grasp:
    """A held vertex: handle name (``left``/``right``) and vertex index (simulation order, outer pin = 0)."""

    handle: str
    vertex: int


@dataclass(frozen=True)
class GraspEvent:
    """One thing a hand did at control step ``step``: ``grasp`` (welded ``handle``'s ``vertex``, the vertex
    ``distance_m`` from the pinch site), ``release`` (let go of it), or ``miss`` (the pinch closed with no vertex
    within ``robot.grasp_radius``: ``handle``/``vertex``/``distance_m`` name the nearest one it could take)."""

    step: int
    side: str
    kind: str
    handle: str | None
    vertex: int | None
    distance_m: float | None

    @property
    def crossed(self) -> bool:
        """A grasp of the other side's handle (the left hand on the right handle)."""
        return self.kind == "grasp" and self.handle != self.side


def first_grasps(events: Sequence[GraspEvent]) -> dict[str, GraspEvent]:
    """Each hand's first weld of an episode (sides that never grasped are left out). The expert's plans open
    with each hand on its own side's handle (the left hand takes the right handle only in a later regrasp), so a
    crossed first grasp is a departure from every demonstration."""
    out: dict[str, GraspEvent] = {}
    for event in events:
        if event.kind == "grasp":
            out.setdefault(event.side, event)
    return out


class GraspController:
    """Activates and releases the two grasp welds from the hands' closure commands.

    Args:
        model: compiled robot world (:func:`dexknot.robot.model.add_robot`).
        params: ``robot`` params (radius, closure thresholds, torque scale).
    """

    def __init__(self, model: mujoco.MjModel, params: RobotParams):
        self.model = model
        self.params = params
        self.eq = {side: model.equality(f"{side}_grasp").id for side in SIDES}
        self.palm = {side: model.body(f"{side}_palm").id for side in SIDES}
        self.pinch = {side: model.site(f"{side}_pinch").id for side in SIDES}
        self.vertex_bodies: dict[str, np.ndarray] = {}
        for handle in HANDLES:
            flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"handle_{handle}")
            n = int(model.flex_vertnum[flex])
            # Pinned end vertices have no body of their own: only 1..n-2 can be grasped.
            self.vertex_bodies[handle] = np.array([model.body(f"handle_{handle}_{i}").id for i in range(1, n - 1)])
        self.held: dict[str, Grasp | None] = {side: None for side in SIDES}
        self.intent: dict[str, str | None] = {side: None for side in SIDES}
        self.events: list[GraspEvent] = []
        # A miss is logged once per closing, not every step the empty pinch stays closed.
        self._closed_empty: dict[str, bool] = {side: False for side in SIDES}
        # Finger geoms of each hand (the only robot geoms that collide) and their collision bits.
        self.finger_geoms = {side: np.array([g for g in range(model.ngeom) if model.geom_contype[g]
                                             and model.body(int(model.geom_bodyid[g])).name.startswith(f"{side}_")])
                             for side in SIDES}
        self._contype = {side: model.geom_contype[self.finger_geoms[side]].copy() for side in SIDES}

    def intend(self, side: str, handle: str | None) -> None:
        """The handle (``left``/``right``) the next closing pinch of ``side`` takes, or None for either."""
        if handle is not None and handle not in self.vertex_bodies:
            raise ValueError(f"grasp intent of the {side} hand: unknown handle {handle!r}, expected one of "
                             f"{sorted(self.vertex_bodies)}")
        self.intent[side] = handle

    def nearest_vertex(self, data: mujoco.MjData, side: str, handle: str | None = None) -> tuple[Grasp | None, float]:
        """The grasp-able vertex nearest the pinch site of ``side`` (of ``handle`` only, if given) and its distance (m)."""
        pinch = data.site_xpos[self.pinch[side]]
        best, best_dist = None, np.inf
        for name, bodies in self.vertex_bodies.items():
            if handle is not None and name != handle:
                continue
            dist = np.linalg.norm(data.xpos[bodies] - pinch, axis=1)
            k = int(np.argmin(dist))
            if dist[k] < best_dist:
                best, best_dist = Grasp(name, k + 1), float(dist[k])
        return best, best_dist

    def attach(self, data: mujoco.MjData, side: str, grasp: Grasp) -> None:
        """Weld ``grasp``'s vertex to the palm of ``side`` at their current relative pose."""
        m = self.model
        eq = self.eq[side]
        body2 = int(self.vertex_bodies[grasp.handle][grasp.vertex - 1])
        body1 = self.palm[side]
        m.eq_obj2id[eq] = body2
        rot1 = data.xmat[body1].reshape(3, 3)
        rel_pos = rot1.T @ (data.xpos[body2] - data.xpos[body1])
        rel_quat, inv1 = np.zeros(4), np.zeros(4)
        mujoco.mju_negQuat(inv1, data.xquat[body1])
        mujoco.mju_mulQuat(rel_quat, inv1, data.xquat[body2])
        # eq_data of a weld: anchor on body2 (3), pose of body2 in body1 (3 + 4), torque scale.
        m.eq_data[eq, 0:3] = 0.0
        m.eq_data[eq, 3:6] = rel_pos
        m.eq_data[eq, 6:10] = rel_quat
        m.eq_data[eq, 10] = self.params.grasp_torquescale
        data.eq_active[eq] = 1
        # A holding hand's fingers are wrapped round the rope the weld holds; their contacts with
        # it would fight the weld (measured: stretch blow-ups), so they stop colliding until release.
        m.geom_contype[self.finger_geoms[side]] = 0
        self.held[side] = grasp

    def release(self, data: mujoco.MjData, side: str) -> None:
        data.eq_active[self.eq[side]] = 0
        self.model.geom_contype[self.finger_geoms[side]] = self._contype[side]
        self.held[side] = None

    def update(self, data: mujoco.MjData, command: np.ndarray, step: int) -> None:
        """Apply the closure thresholds of both hands at control step ``step`` (call after ``mj_forward``);
        what changed is appended to :attr:`events`."""
        for side in SIDES:
            closure = pinch_closure(command, side)
            if self.held[side] is None and closure >= self.params.grasp_close:
                grasp, dist = self.nearest_vertex(data, side, self.intent[side])
                if grasp is not None and dist <= self.params.grasp_radius:
                    self.attach(data, side, grasp)
                    self.events.append(GraspEvent(step, side, "grasp", grasp.handle, grasp.vertex, round(dist, 4)))
                    self._closed_empty[side] = False
                elif not self._closed_empty[side]:
                    self.events.append(GraspEvent(step, side, "miss", grasp.handle if grasp else None,
                                                  grasp.vertex if grasp else None,
                                                  round(dist, 4) if grasp else None))
                    self._closed_empty[side] = True
            elif self.held[side] is not None and closure < self.params.grasp_open:
                held = self.held[side]
                self.release(data, side)
                self.events.append(GraspEvent(step, side, "release", held.handle, held.vertex, None))
            elif closure < self.params.grasp_close:
                self._closed_empty[side] = False
