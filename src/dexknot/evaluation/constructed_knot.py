"""Constructed knots: "ideal hands" tie the two handles together while the robot holds still.

The positive family ``constructed`` of the knot check's suite (:mod:`dexknot.evaluation.knot_validation`)
needs knots whose truth is known by construction. :class:`ConstructedKnot` is a
:class:`dexknot.sim.episode.Commander` that keeps the robot at its start posture with open hands
(the arms start beside the bag, out of the path) and drives a few handle vertices (its "fingers")
along a scripted path by a spring-damper force on each vertex body, written to
``data.xfrc_applied`` before every physics substep (the episode loop's ``before_substep`` hook: held
for a whole control period, the same law is unstable)::

    F = kp (target - x) - kd v,   |F| <= max_force

Every force is zero for the last ``release_steps`` steps, so the end-of-episode tug judges a knot that
stands on its own. A path is a list of named :class:`Waypoint` s in the bag frame relative to the
pins (origin: the midpoint of the two inner pins; heights in half handle lengths), so it fits every
bag and start state; targets are interpolated linearly between them. ``construction`` chooses it:

- ``clasp`` (default): :data:`CLASP_PATH`, the scripted expert's clasp plan done by one finger per
  handle: the right bight through the left eye, over the left apex and laid beside it, the left apex
  pulled back: each handle ends through the other's eye.
- ``twist``: two fingers hold each apex open as a bar; both apexes circle each other about the bag's
  vertical axis by ``twist_deg`` (the two handles, taken as strands, twist around each other), then
  are pulled apart.
- ``wrap``: the left eye leant over to the right handle, the right apex circles the left inner leg
  by ``twist_deg``, then both are pulled apart.

``variant``: ``knot``; ``unwrapped``, the control that must not count (clasp: the bight taken back
out of the eye instead of over the apex; twist and wrap: circled back by ``twist_deg``), with the
same pull and release; ``loose``, the path without its last waypoint (the final pull).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from dexknot.config.evaluation import ConstructedKnotParams
from dexknot.sim.bag_model import HANDLES
from dexknot.sim.episode import StepObservation
from dexknot.sim.knot_tug import flex_vertex_rows
from dexknot.sim.robot_world import RobotWorld

CONSTRUCTED_VARIANTS = ("knot", "unwrapped", "loose")
# Which side of the bag's mid-plane (bag y) each handle's apex starts the twist on.
_SIDE_SIGN = {"left": 1.0, "right": -1.0}


# The ``clasp`` construction: the path of the scripted expert's clasp plan (expert.script.plan: clasp, the one
# plan whose knots held the tug, docs/knot_check.md) as its pinches moved in bag04 VC seed 0, measured in the bag
# frame (origin: the inner pins' midpoint). Per waypoint: name, time (fraction of the steps before the release),
# and per handle moved: x (m, bag x: + behind the eyes), the pin its y is taken from, y offset from it (m),
# height (of the half handle). A handle not named holds its last target. The expert pinches the apexes after
# lifting its hands over them; the ideal fingers first lift each apex above its own pins, so that neither bight
# crosses the other eye on its way up. The left apex is lowered and the bight laid beside it at 0.45 of the half
# handle, not the expert's 0.33: the bight then hooks the left handle beside its apex, where the tug cannot pull it
# down the inner leg and out of the eye (at 20 N/m, 1 N: held the tug in 3 of 12 starts, bags 04/06/07 x VC/HC x
# seeds 0-1, against 1 of 12 at 0.33; 0.5/0.55 and a higher carry to the front: the same 3).
CLASP_PATH = (
    ("lift", 0.12, {"left": (0.0, "left_middle", 0.0, 0.5), "right": (0.0, "right_middle", 0.0, 0.5)}),
    ("left_lean_right_before_eye", 0.30, {"left": (0.005, "right_inner", -0.004, 0.56),
                                          "right": (-0.057, "left_inner", -0.002, 0.17)}),
    ("right_through_left_eye", 0.50, {"right": (0.063, "left_inner", -0.019, 0.155)}),
    ("left_lowered", 0.55, {"left": (0.004, "right_inner", -0.004, 0.45)}),
    ("right_behind_out", 0.60, {"right": (0.082, "right_inner", -0.011, 0.35)}),
    ("right_over_left_apex", 0.65, {"right": (0.081, "right_middle", 0.008, 0.48)}),
    ("right_to_front", 0.70, {"right": (0.001, "right_middle", -0.005, 0.56)}),
    ("right_down_beside", 0.80, {"right": (-0.003, "right_middle", -0.004, 0.45)}),
    ("left_pulled_back", 0.90, {"left": (0.004, "left_inner", -0.004, 0.46)}),
)


@dataclass(frozen=True)
class Waypoint:
    """Finger targets (bag frame, m, relative to the inner pins' midpoint) reached at control step ``step``."""

    name: str
    step: int
    targets: dict[str, np.ndarray]  # per handle, (F, 3): one row per finger


def ideal_hand_force(target: np.ndarray, position: np.ndarray, velocity: np.ndarray, kp: float, kd: float,
                     max_force: float) -> np.ndarray:
    """Spring-damper force (N, (3,)) of an ideal finger on a vertex: ``kp (target - x) - kd v``, at most ``max_force``.

    Args:
        target, position: (3,) world positions (m). velocity: (3,) the vertex's world velocity (m/s).
        kp: stiffness (N/m). kd: damping (N s/m). max_force: largest force magnitude (N).
    """
    force = kp * (np.asarray(target, float) - position) - kd * np.asarray(velocity, float)
    norm = float(np.linalg.norm(force))
    return force * (max_force / norm) if norm > max_force else force


class ConstructedKnot:
    """A commander for :func:`dexknot.sim.episode.simulate_episode`: the robot holds still while ideal fingers
    tie the handles (module docstring). ``waypoints`` is the path; ``forces`` the last forces applied (N)."""

    def __init__(self, world: RobotWorld, params: ConstructedKnotParams, steps: int, control_rate: float,
                 variant: str = "knot"):
        if variant not in CONSTRUCTED_VARIANTS:
            raise ValueError(f"unknown constructed-knot variant {variant!r}; expected one of {CONSTRUCTED_VARIANTS}")
        self.world, self.params, self.steps, self.variant = world, params, steps, variant
        # Physics substeps per control step, as the episode loop steps them.
        self.substeps = max(1, int(round(1.0 / (world.model.opt.timestep * control_rate))))
        self._step = 0
        self.q = world.robot.qpos(world.data).copy()
        model = world.model
        self.finger_bodies = {}  # per handle, the vertex bodies of its fingers, in the order of its fractions
        fractions = ({"left": [params.clasp_left_finger], "right": [params.clasp_right_finger]}
                     if params.construction == "clasp" else {h: params.finger_fractions for h in HANDLES})
        for handle in HANDLES:
            rows = flex_vertex_rows(model, handle)
            vertices = [int(np.rint(f * (rows.stop - rows.start - 1))) for f in fractions[handle]]
            self.finger_bodies[handle] = [int(model.flex_vertbodyid[rows.start + v]) for v in vertices]
        self.rotation = world.pose.rotation()
        inner_pins = [world.vertices("left")[-1], world.vertices("right")[-1]]
        self.origin = np.mean(inner_pins, axis=0)
        self.release_step = max(0, steps - params.release_steps)
        self.waypoints = self._finish(self._path())
        self.forces = {h: np.zeros((len(fractions[h]), 3)) for h in HANDLES}
        self._velocity = np.zeros(6)
        self._segment = self._targets_of_step(0)

    def _to_world(self, points: np.ndarray) -> np.ndarray:
        return self.origin + points @ self.rotation.T

    def _to_bag(self, point: np.ndarray) -> np.ndarray:
        return (np.asarray(point, float) - self.origin) @ self.rotation

    def _path(self) -> list[Waypoint]:
        half_length = 0.5 * float(np.mean([self.world.rest_length[h] for h in HANDLES]))
        start = {h: self._to_bag(self.world.data.xpos[self.finger_bodies[h]]) for h in HANDLES}
        paths = {"clasp": self._clasp_path, "twist": self._twist_path, "wrap": self._wrap_path}
        return paths[self.params.construction](start, half_length)

    def _bar(self, centre: np.ndarray, along: np.ndarray) -> np.ndarray:
        """(F, 3) targets of two or more fingers on a bar ``bar_length`` long through ``centre`` along ``along``:
        the eye held open across its top."""
        fractions = np.asarray(self.params.finger_fractions, float)
        spread = np.ptp(fractions)
        offsets = (fractions - fractions.mean()) / spread if spread > 0 else np.zeros(len(fractions))
        return centre + 0.5 * self.params.bar_length * offsets[:, None] * along

    def _turns(self) -> list[float]:
        """Angles (deg) of the twist's waypoints: out to ``twist_deg``, and for ``unwrapped`` back to 0."""
        p = self.params
        turns = list(np.linspace(0.0, p.twist_deg, p.twist_waypoints + 1)[1:])
        if self.variant == "unwrapped":
            turns += list(np.linspace(p.twist_deg, 0.0, p.twist_waypoints + 1)[1:])
        return [float(t) for t in turns]

    def _pulled_apart(self, half_length: float, along: np.ndarray) -> dict[str, np.ndarray]:
        p = self.params
        return {h: self._bar(np.array([0.0, _SIDE_SIGN[h] * p.pull_apart * half_length, p.pull_height * half_length]),
                             along) for h in HANDLES}

    def _twist_path(self, start: dict[str, np.ndarray], half_length: float) -> list[Waypoint]:
        """Both apexes circle each other about the bag's vertical axis, then are pulled apart."""
        p = self.params
        height, n = p.lift_height * half_length, self.release_step

        def on_circle(angle_deg: float) -> dict[str, np.ndarray]:
            out = {}
            for handle in HANDLES:
                phi = np.radians(90.0 * _SIDE_SIGN[handle] + angle_deg)
                centre = np.array([p.twist_radius * np.cos(phi), p.twist_radius * np.sin(phi), height])
                out[handle] = self._bar(centre, _SIDE_SIGN[handle] * np.array([-np.sin(phi), np.cos(phi), 0.0]))
            return out

        t_lift, t_twist = int(round(p.t_lift * n)), int(round(p.t_twist * n))
        turns = self._turns()
        path = [Waypoint("start", 0, start), Waypoint("lift", t_lift, on_circle(0.0))]
        for k, angle in enumerate(turns, start=1):
            path.append(Waypoint(f"twist_{k}", t_lift + int(round(k * (t_twist - t_lift) / len(turns))),
                                 on_circle(angle)))
        path.append(Waypoint("pull", int(round(p.t_pull * n)), self._pulled_apart(half_length, np.array([-1.0, 0, 0]))))
        return path

    def _wrap_path(self, start: dict[str, np.ndarray], half_length: float) -> list[Waypoint]:
        """The right bight makes a round turn about the left inner leg, the left eye leaning over to the right."""
        p = self.params
        height, bar = p.lift_height * half_length, self._bar
        left_pin = self._to_bag(self.world.vertices("left")[-1])
        left_apex = np.array([0.0, left_pin[1] - p.wrap_lean, height])
        centre = left_pin + p.wrap_at * (left_apex - left_pin)
        eye = np.array([0.0, 1.0, 0.0])  # the left eye stays in its plane (bag y-z), held open across its top
        closed = np.zeros(3)  # the right fingers hold its bight tip closed: a narrow bight through the eye

        def right_at(angle_deg: float) -> np.ndarray:
            phi = np.radians(-90.0 + angle_deg)
            return bar(centre + p.wrap_radius * np.array([np.cos(phi), np.sin(phi), 0.0]), closed)

        n = self.release_step
        t_lift, t_wrap = int(round(p.t_lift * n)), int(round(p.t_twist * n))
        path = [Waypoint("start", 0, start),
                Waypoint("lift", t_lift, {"left": bar(left_apex, eye), "right": right_at(0.0)})]
        turns = self._turns()
        for k, angle in enumerate(turns, start=1):
            step = t_lift + int(round(k * (t_wrap - t_lift) / len(turns)))
            path.append(Waypoint(f"twist_{k}", step, {"left": bar(left_apex, eye), "right": right_at(angle)}))
        path.append(Waypoint("pull", int(round(p.t_pull * n)), self._pulled_apart(half_length, eye)))
        return path

    def _clasp_path(self, start: dict[str, np.ndarray], half_length: float) -> list[Waypoint]:
        """The scripted expert's ``clasp`` plan as ideal fingers do it (:data:`CLASP_PATH`), then a hold."""
        pins = {h: self._to_bag(self.world.vertices(h)[[0, -1]]) for h in HANDLES}
        anchors = {f"{h}_inner": pins[h][1][1] for h in HANDLES}
        anchors.update({f"{h}_middle": float(np.mean(pins[h][:, 1])) for h in HANDLES})
        n = self.release_step
        path = [Waypoint("start", 0, start)]
        current = dict(start)
        table = CLASP_PATH
        if self.variant == "unwrapped":  # the control: the bight goes back out of the eye instead of over the apex
            names = [row[0] for row in CLASP_PATH]
            through, over = names.index("right_through_left_eye"), names.index("right_over_left_apex")
            before_eye = CLASP_PATH[through - 1][2]["right"]
            back_out = ("right_back_out_of_left_eye", CLASP_PATH[over][1], {"right": before_eye})
            table = CLASP_PATH[:over] + (back_out,) + CLASP_PATH[names.index("left_pulled_back"):]
        for name, time, moves in table:
            for handle, (x, anchor, dy, z) in moves.items():
                current[handle] = np.array([[x, anchors[anchor] + dy, z * half_length]])
            path.append(Waypoint(name, int(round(time * n)), dict(current)))
        return path

    def _finish(self, path: list[Waypoint]) -> list[Waypoint]:
        """The path as planned, or for ``loose`` without its final pull (the fingers hold the last twist)."""
        if self.variant == "loose":
            return path[:-1]
        return path

    def target(self, handle: str, step: int) -> np.ndarray:
        """The handle's finger targets (world, m, (F, 3)) at control step ``step``, interpolated between waypoints."""
        points = self.waypoints
        for before, after in zip(points[:-1], points[1:]):
            if step <= after.step:
                span = max(1, after.step - before.step)
                w = float(np.clip((step - before.step) / span, 0.0, 1.0))
                return self._to_world((1.0 - w) * before.targets[handle] + w * after.targets[handle])
        return self._to_world(points[-1].targets[handle])

    def _targets_of_step(self, step: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per handle, the finger targets at control steps ``step`` and ``step + 1`` (world, m, (F, 3))."""
        return {h: (self.target(h, step), self.target(h, step + 1)) for h in HANDLES}

    def command(self, observation: StepObservation) -> np.ndarray:
        self._step = observation.step
        self._segment = self._targets_of_step(self._step)  # once per control step, not per substep
        return self.q

    def before_substep(self, world: RobotWorld, substep: int) -> None:
        """Write each finger's force for the next physics substep (zero from ``release_step`` on)."""
        d, m = world.data, world.model
        fraction = (substep + 1) / self.substeps
        for handle in HANDLES:
            now, after = self._segment[handle]
            targets = (1.0 - fraction) * now + fraction * after
            for i, body in enumerate(self.finger_bodies[handle]):
                if self._step >= self.release_step:
                    force = np.zeros(3)
                else:
                    mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, self._velocity, 0)
                    force = ideal_hand_force(targets[i], d.xpos[body], self._velocity[3:], self.params.kp,
                                             self.params.kd, self.params.max_force)
                d.xfrc_applied[body, :3] = force
                self.forces[handle][i] = force

    def after_step(self, world: RobotWorld) -> None:
        pass
