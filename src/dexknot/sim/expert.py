"""The scripted knotting expert: waypoints from the true handle state, IK, hand-closure schedules.

The four stages of the task, as both hands do them (times are ``expert.script.t_*``
fractions of the episode, each jittered by ``timing_jitter``):

1. *Thread* (to ``t_thread``). The left hand pinches the left handle's apex and lifts it
   (``present_height``) so its eye stands open; the right hand pinches the right handle
   at ``right_grasp_fraction`` of its inner part and carries it in front of the left eye
   (``eye_depth`` before the eye's centre along its normal, following the eye while it is
   lifted), then pushes the bight through the eye along that normal, slowly because that
   is where the ropes touch. The eye's centre lies ``eye_position`` of the way from the left
   inner pin to the centroid of the left handle's vertices; its normal is that of the
   plane fitted to them, pointing from the side the right hand is on to the other (the
   eye of a lifted handle faces any way the start state left it, so a fixed threading
   direction often missed it; measured: a push along the bag's +x crossed the eye in
   none of 12 HC starts, and one towards a fixed side undid a threading that lifting the
   eye over the right rope had already made).
2. *Right hook* (to ``t_hook``). Still holding the bight, the right hand moves behind the
   left handle's inner part near its pin (``hook_offset`` behind the point at
   ``hook_fraction`` of the handle, along the eye normal of the threading) so the bight
   wraps it, and from then on follows that point as it moves; the left hand lets the left
   apex go. Near the pin the eye cannot slip off the bight when it falls (measured: hooked
   at keypoint 4, 12 of 14 stable failures had lost the threading, most as the apex was let go).
3. *Left hook* (to ``t_regrasp``). The left hand pinches the right handle's outer part
   (``left_grasp_fraction`` of its arc from the outer pin).
4. *Tighten* (to ``t_pull``). Both hands pull (``pull_left``, ``pull_right``) and hold; the
   pull pauses while a handle is stretched past ``pull_stretch_limit``.

``expert.script.plan: clasp`` ties the knot differently (the stages above tie none that holds the
tug: a bight through an eye pulls back out). The left apex is presented leaning towards the right
handle (``clasp_lean``), the bight is threaded as above, the left apex is lowered
(``clasp_lower``), the right hand lifts the bight over the left handle beside the pinch
(``clasp_over_fraction``, ``clasp_over_height``, ``clasp_offset`` behind it), carries it to the
front and rests it there beside the left apex (``clasp_rest_level`` half handle lengths above the inner pins), and
the left hand holds its apex where it is (``clasp_pull_back``, ``clasp_pull_up`` = 0: pulling it back upright pulled
the bight back out of the left eye): the right handle, through the left eye, now wraps the left inner leg, and the
left leg lies in the right eye. Both hands keep holding; the tug releases them. Its phases are
``t_clasp_*`` (not jittered) and the moves over the leg pause on a taut handle.

Every target is computed when its phase starts, from the current true handle vertices
and keypoints (so it follows the bag as it moves), plus a uniform jitter of
``randomisation`` metres; a hand reaching for a vertex to pinch follows that vertex every
step (fingers brush the ropes on the way), and names the handle it means to pinch to the
grasp controller (:meth:`dexknot.sim.grasp.GraspController.intend`). Targets are
interpolated with a smoothstep at the control rate and solved to joint angles by
:class:`dexknot.sim.ik.ArmIK` from the previous solution, keeping each hand's home
orientation (soft orientation term).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from dexknot.config import ExpertScriptParams
from dexknot.core.joints import N_JOINTS, SIDES, joint_slice
from dexknot.robot.model import hand_command
from dexknot.sim.keypoints import keypoints_from_handles, point_at_fraction
from dexknot.sim.robot_world import RobotWorld

Target = Callable[[], np.ndarray]

# The staged predicates of the knot check (dexknot.sim.knot_check) each plan passes when it tied its knot:
# thread_hook makes the task's hooks (S1 threaded, S2 the right pinch on the left inner part, S3 the left
# pinch on the right outer part); clasp threads (S1) but its hands keep their own handles, so it never
# makes those hooks (measured: S3 in none of 12 clasp episodes, 5 of which held the tug).
PLAN_STAGES = {"thread_hook": ("S1", "S2", "S3"), "clasp": ("S1",)}


@dataclass
class Segment:
    """Move one hand's pinch to ``target()`` by step ``end``, closure ramping to ``closure``.

    The target is computed when the segment starts, or every step if ``track`` (the hand then
    follows a handle part that moves, e.g. the hooked left inner part). A ``yield_to_stretch``
    segment (the tightening pull) pauses while a handle is stretched past
    ``pull_stretch_limit``, as a person stops pulling when the rope goes taut. ``grasp``
    names the handle the hand means to pinch from this segment on (None: keep the last).
    """

    end: int
    target: Target | None
    closure: float
    track: bool = False
    yield_to_stretch: bool = False
    grasp: str | None = None


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class ScriptedExpert:
    """Produces the (26,) joint command of every control step of one episode.

    Args:
        world: the settled robot world (read for the current handle state; not stepped here).
        params: ``expert.script``.
        steps: episode length in control steps; the plan's phases are fractions of
            ``min(steps, params.plan_steps)`` (past its end the hands hold).
        rng: randomisation of waypoints and phase boundaries.
    """

    def __init__(self, world: RobotWorld, params: ExpertScriptParams, steps: int, rng: np.random.Generator):
        self.world = world
        self.params = params
        self.steps = min(steps, params.plan_steps)  # the plan's time base
        self.rng = rng
        self.rot_bag = world.pose.rotation()
        data = world.data
        self.home_rot = {s: data.site(f"{s}_pinch").xmat.reshape(3, 3).copy() for s in SIDES}
        self.q_arm = {s: world.robot.qpos(data)[joint_slice(s, "arm")] for s in SIDES}
        self.q_home = {s: q.copy() for s, q in self.q_arm.items()}
        self.plan = self._plan()
        self._index = {s: -1 for s in SIDES}
        self._start_pos = {s: world.site(s, "pinch") for s in SIDES}
        self._start_closure = {s: 0.0 for s in SIDES}
        self._segment_start = {s: 0 for s in SIDES}
        self._target = {s: world.site(s, "pinch") for s in SIDES}
        self._closure = {s: 0.0 for s in SIDES}
        self._goal = {s: world.site(s, "pinch") for s in SIDES}
        self._paused = {s: 0 for s in SIDES}  # steps the current segment was paused (taut handle)
        self._eye_normal = self._bag([1.0, 0.0, 0.0])  # fixed when the bight is pushed through the eye

    # ----- state read-outs -----
    def _bag(self, offset) -> np.ndarray:
        return self.rot_bag @ np.asarray(offset, float)

    def _jitter(self) -> np.ndarray:
        return self.rng.uniform(-self.params.randomisation, self.params.randomisation, size=3)

    def _keypoints(self) -> np.ndarray:
        return keypoints_from_handles(self.world.vertices("left"), self.world.vertices("right"))

    def _vertex(self, handle: str, fraction: float) -> np.ndarray:
        verts = self.world.vertices(handle)
        return verts[int(np.clip(round(fraction * (len(verts) - 1)), 1, len(verts) - 2))]

    def _eye(self) -> tuple[np.ndarray, np.ndarray]:
        """Threading point (3,) inside the left eye and the eye's unit normal (3,), away from the right hand (world, m).

        The point is ``eye_position`` of the way from the left inner pin to the centroid of the
        left handle's vertices; the normal is the least-variance axis of those vertices (the
        plane of the arch), signed to point away from the right hand's pinch (the bight it
        holds is pushed from its own side of the eye to the other).
        """
        verts = self.world.vertices("left")
        centroid = verts.mean(axis=0)
        point = verts[-1] + self.params.eye_position * (centroid - verts[-1])
        normal = np.linalg.svd(verts - centroid)[2][-1]
        if (self.world.site("right", "pinch") - point) @ normal > 0:
            normal = -normal
        return point, normal

    def _hook_point(self) -> np.ndarray:
        """Where the right hand holds the bight: ``hook_offset`` behind the left handle at ``hook_fraction`` (world, m)."""
        p = self.params
        left = self.world.vertices("left")
        point = point_at_fraction(left, p.hook_fraction) + p.hook_offset * self._eye_normal
        point[2] = max(point[2], left[-1, 2] + p.hook_min_height)
        return point

    def _before_eye(self) -> np.ndarray:
        point, normal = self._eye()
        return point - self.params.eye_depth * normal

    def _through_eye(self) -> np.ndarray:
        point, normal = self._eye()
        self._eye_normal = normal
        return point + self.params.eye_depth * normal

    def _present_point(self) -> np.ndarray:
        verts = self.world.vertices("left")
        mid = 0.5 * (verts[0] + verts[-1])
        half_gap = 0.5 * np.linalg.norm(verts[-1] - verts[0])
        half_length = 0.5 * self.world.rest_length["left"]
        height = self.params.present_height * np.sqrt(max(half_length ** 2 - half_gap ** 2, 0.0))
        return mid + np.array([0.0, 0.0, height])

    def _toward_right(self) -> np.ndarray:
        """Horizontal unit vector (3,) from the left inner pin to the right inner pin (world)."""
        r = self.world.vertices("right")[-1] - self.world.vertices("left")[-1]
        r[2] = 0.0
        return r / np.linalg.norm(r)

    def _clasp_point(self, behind: float, toward_right: float, up: float, over: bool) -> np.ndarray:
        """A clasp waypoint (3,): the left pinch, or (``over``) the left handle at ``clasp_over_fraction``,
        offset ``behind`` along the threading normal, ``toward_right`` and ``up`` (world, m)."""
        base = (point_at_fraction(self.world.vertices("left"), self.params.clasp_over_fraction) if over
                else self.world.site("left", "pinch"))
        return base + behind * self._eye_normal + toward_right * self._toward_right() + np.array([0.0, 0.0, up])

    def _rest_point(self, behind: float) -> np.ndarray:
        """Where the clasp's bight rests (3,): the over point offset ``behind`` along the threading normal, at
        ``clasp_rest_level`` half handle lengths (mean of both handles' rest lengths) above the inner pins' midpoint
        (world, m)."""
        point = self._clasp_point(behind, 0.0, 0.0, over=True)
        half_length = 0.25 * (self.world.rest_length["left"] + self.world.rest_length["right"])
        pin_height = 0.5 * (self.world.vertices("left")[-1, 2] + self.world.vertices("right")[-1, 2])
        point[2] = pin_height + self.params.clasp_rest_level * half_length
        return point

    # ----- the plan -----
    def _pinch(self, grasp: Target, handle: str, t_grasp: int, close: int) -> list[Segment]:
        """Reach for ``grasp()`` (followed every step), from ``approach`` off it, and close on it by ``t_grasp``.

        Three segments: to ``approach`` (bag frame, m) off the moving grasp point by ``t_grasp - close - 2``,
        onto it by ``t_grasp - close`` (the hand names ``handle`` to the grasp controller from the first),
        then the closure ramps to 1 over the last ``close`` steps.
        """
        approach = np.asarray(self.params.approach, float)
        return [
            Segment(t_grasp - close - 2, lambda: grasp() + self._bag(approach), 0.0, track=True, grasp=handle),
            Segment(t_grasp - close, grasp, 0.0, track=True),
            Segment(t_grasp, None, 1.0),
        ]

    def _grasp_and_thread(self, grasp_bight: Target, eye_jitter: np.ndarray, t_grasp: int, close: int,
                          t_present: int, t_thread: int) -> list[Segment]:
        """The right hand's opening of both plans: pinch the bight, hold it before the left eye, push it through.

        ``eye_jitter`` (3,) (m) offsets both eye waypoints; the hand follows the eye while the left hand lifts it
        (to ``t_present``), then pushes along the eye's normal by ``t_thread`` (fixing ``_eye_normal``).
        """
        return [
            *self._pinch(grasp_bight, "right", t_grasp, close),
            Segment(t_present, lambda: self._before_eye() + eye_jitter, 1.0, track=True),
            Segment(t_thread, lambda: self._through_eye() + eye_jitter, 1.0),
        ]

    def _plan(self) -> dict[str, list[Segment]]:
        if self.params.plan == "clasp":
            return self._clasp_plan()
        return self._thread_hook_plan()

    def _clasp_plan(self) -> dict[str, list[Segment]]:
        """Thread the bight through the leaned left eye, carry it back over the left inner leg, rest it beside the apex."""
        p = self.params
        n = self.steps

        def at(fraction: float) -> int:
            return int(np.clip(round(fraction * n), 1, n - 1))

        close = max(1, int(round(p.close_fraction * n)))
        t_grasp, t_present, t_thread = at(p.t_grasp), at(p.t_present), at(p.t_thread)
        t_present = max(t_present, t_grasp + close + 1)
        t_thread = max(t_thread, t_present + 2)
        # Phases in order whatever the params say (each at least one step).
        t_lower = max(at(p.t_clasp_lower), t_thread + 1)
        t_up = max(at(p.t_clasp_up), t_lower + 1)
        t_over = max(at(p.t_clasp_over), t_up + 1)
        t_down = max(at(p.t_clasp_down), t_over + 1)
        t_pull = min(max(at(p.t_clasp_pull), t_down + 1), n - 1)
        jit = {k: self._jitter() for k in ("apex", "bight", "eye", "present")}
        grasp_apex: Target = lambda: self._keypoints()[2] + jit["apex"]
        grasp_bight: Target = lambda: self._vertex("right", p.clasp_grasp_fraction) + jit["bight"]
        a, h = p.clasp_offset, p.clasp_over_height
        back, lift = p.clasp_pull_back, p.clasp_pull_up
        left = [
            *self._pinch(grasp_apex, "left", t_grasp, close),
            Segment(t_present, lambda: self._present_point() + p.clasp_lean * self._toward_right() + jit["present"],
                    1.0),
            Segment(t_thread, None, 1.0),
            Segment(t_lower, lambda: self._clasp_point(0.0, 0.0, -p.clasp_lower, over=False), 1.0),
            Segment(t_down, None, 1.0),
            Segment(t_pull, lambda: self._clasp_point(0.0, -back, lift, over=False), 1.0, yield_to_stretch=True),
            Segment(n, None, 1.0),
        ]
        right = [
            *self._grasp_and_thread(grasp_bight, jit["eye"], t_grasp, close, t_present, t_thread),
            Segment(t_lower, None, 1.0),
            Segment(t_up, lambda: self._clasp_point(a, 0.0, h, over=True), 1.0, yield_to_stretch=True),
            Segment(t_over, lambda: self._clasp_point(-a, 0.0, h, over=True), 1.0, yield_to_stretch=True),
            Segment(t_down, lambda: self._rest_point(-a), 1.0, track=True),
            Segment(t_pull, lambda: self._rest_point(-a), 1.0, yield_to_stretch=True),
            Segment(n, None, 1.0),
        ]
        return {"left": left, "right": right}

    def _thread_hook_plan(self) -> dict[str, list[Segment]]:
        p = self.params
        n = self.steps

        def at(fraction: float) -> int:
            jitter = self.rng.uniform(-p.timing_jitter, p.timing_jitter) if p.timing_jitter > 0 else 0.0
            return int(np.clip(round((fraction + jitter) * n), 1, n - 1))

        close = max(1, int(round(p.close_fraction * n)))
        t_grasp, t_present, t_thread = at(p.t_grasp), at(p.t_present), at(p.t_thread)
        t_hook, t_regrasp, t_pull = at(p.t_hook), at(p.t_regrasp), at(p.t_pull)
        t_present = max(t_present, t_grasp + close + 1)
        t_thread = max(t_thread, t_present + 2)
        t_hook = max(t_hook, t_thread + 2)
        t_regrasp = max(t_regrasp, t_hook + close + 2)
        t_pull = min(max(t_pull, t_regrasp + close + 1), n)
        jit = {k: self._jitter() for k in ("apex", "bight", "eye", "hook", "outer", "pull_l", "pull_r", "present")}
        grasp_apex: Target = lambda: self._keypoints()[2] + jit["apex"]
        grasp_bight: Target = lambda: self._vertex("right", p.right_grasp_fraction) + jit["bight"]
        grasp_outer: Target = lambda: self._vertex("right", p.left_grasp_fraction) + jit["outer"]
        hold: dict[str, Target] = {s: (lambda s=s: self.world.site(s, "pinch")) for s in SIDES}
        hook: Target = lambda: self._hook_point() + jit["hook"]
        left = [
            *self._pinch(grasp_apex, "left", t_grasp, close),
            Segment(t_present, lambda: self._present_point() + jit["present"], 1.0),
            Segment(t_hook - close, None, 1.0),
            Segment(t_hook, None, 0.0),
            *self._pinch(grasp_outer, "right", t_regrasp, close),
            Segment(t_pull, lambda: hold["left"]() + self._bag(p.pull_left) + jit["pull_l"], 1.0,
                    yield_to_stretch=True),
            Segment(n, None, 1.0, yield_to_stretch=True),
        ]
        right = [
            *self._grasp_and_thread(grasp_bight, jit["eye"], t_grasp, close, t_present, t_thread),
            Segment(t_hook, hook, 1.0),
            Segment(t_regrasp, hook, 1.0, track=True),
            Segment(t_pull, lambda: hook() + self._bag(p.pull_right) + jit["pull_r"], 1.0, track=True,
                    yield_to_stretch=True),
            Segment(n, lambda: hook() + self._bag(p.pull_right) + jit["pull_r"], 1.0, track=True,
                    yield_to_stretch=True),
        ]
        return {"left": left, "right": right}

    def _advance(self, side: str, step: int) -> Segment:
        """The segment of ``side`` active at ``step``; entering one fixes its start and goal."""
        plan = self.plan[side]
        while self._index[side] < 0 or (step >= plan[self._index[side]].end and self._index[side] < len(plan) - 1):
            self._segment_start[side] = plan[self._index[side]].end if self._index[side] >= 0 else 0
            self._index[side] += 1
            segment = plan[self._index[side]]
            self._start_pos[side] = self._target[side].copy()
            self._start_closure[side] = self._closure[side]
            self._paused[side] = 0
            self._goal[side] = segment.target() if segment.target is not None else self._start_pos[side]
            if segment.grasp is not None:
                self.world.grasps.intend(side, segment.grasp)
        return plan[self._index[side]]

    def target(self, side: str) -> np.ndarray:
        """The pinch waypoint (3,) of ``side`` at the last commanded step (world, m)."""
        return self._target[side].copy()

    def command(self, step: int) -> np.ndarray:
        """(26,) joint command (rad) for control step ``step`` (0-based)."""
        out = np.zeros(N_JOINTS)
        sim_qpos = self.world.data.qpos.copy()
        taut = float(np.abs(self.world.stretch()).max()) > self.params.pull_stretch_limit
        for side in SIDES:
            segment = self._advance(side, step)
            if segment.yield_to_stretch and taut:
                # Hold where the hand is commanded now (a tracked target would keep pulling).
                self._paused[side] += 1
            else:
                if segment.track:
                    self._goal[side] = segment.target()
                start = self._segment_start[side] + self._paused[side]
                frac = _smoothstep((step + 1 - start) / max(segment.end - start, 1))
                self._target[side] = (1 - frac) * self._start_pos[side] + frac * self._goal[side]
                self._closure[side] = (1 - frac) * self._start_closure[side] + frac * segment.closure
            result = self.world.ik[side].solve(self._target[side], self.home_rot[side], self.q_arm[side], sim_qpos,
                                               q_rest=self.q_home[side])
            self.q_arm[side] = result.q
            out[joint_slice(side, "arm")] = result.q
            out[joint_slice(side, "hand")] = hand_command(self._closure[side])
        return out
