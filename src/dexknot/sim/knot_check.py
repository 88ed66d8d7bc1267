"""Success of a knot: the staged check shared by the expert, the evaluation and the tests.

Topology. The Gauss linking number of two closed polylines is computed with the exact
per-segment-pair solid-angle formula of Klenin & Langowski (2000), vectorised over all
segment pairs. Each handle is closed into a loop through the bag rim below it
(:func:`close_through_rim`); each hand's index finger and thumb form a loop
(``finger_loop`` of :class:`KnotObservation`, palm side closed).

Stages (DESIGN.md "Success of a knot"), each must hold for ``knot.hold_steps``
consecutive control steps, and a stage only counts once the previous one was reached:

- S1 threaded. ``physical``: ``|Lk(left loop, right loop)| > knot.link_threshold``.
  ``geometric``: a vertex of one handle has crossed the other handle's eye (the
  surface its closed loop spans) a net nonzero number of times, counted in their relative
  motion (:func:`eye_crossings`: the eye moving over a vertex crosses it as well).
- S2 right hook on the left handle's inner part, S1 still holding. ``physical``: the
  right finger loop links the left handle loop and the left-handle vertex nearest the
  loop lies on its inner part; ``geometric``: the right hand is closed and its
  fingertips are within ``knot.hook_tolerance`` of the left handle's inner part.
- S3 left hook on the right handle's outer part, S1 still holding (same two forms).
- S4 tightened: S1-S3 still hold, the hands are at least ``knot.separation`` apart,
  no handle is stretched past ``knot.max_stretch``, and (``physical`` only) the
  closest approach of the two handles sits within ``knot.crossing_height`` of the rim.

Success = S4 reached within the episode. The physical linking numbers are reported as
diagnostics in either mode. Inner/outer part: handle vertices are in simulation order
(outer pin = 0); a vertex at rest fraction >= ``knot.inner_fraction`` is on the inner part.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dexknot.config import KnotParams

STAGES = ("S1", "S2", "S3", "S4")
SIDES = ("left", "right")


def linking_number(loop_a: np.ndarray, loop_b: np.ndarray) -> float:
    """Gauss linking number of two closed polylines (Klenin & Langowski 2000, exact per segment pair).

    Args:
        loop_a: (N, 3) vertices; the edge from the last vertex back to the first closes it.
        loop_b: (M, 3) vertices, closed the same way.
    Returns:
        The linking number (a float that is an integer up to rounding for disjoint loops).
    """
    a0 = np.asarray(loop_a, float)
    b0 = np.asarray(loop_b, float)
    a1, b1 = np.roll(a0, -1, axis=0), np.roll(b0, -1, axis=0)
    p1, p2 = a0[:, None, :], a1[:, None, :]
    p3, p4 = b0[None, :, :], b1[None, :, :]
    r13, r14, r23, r24 = p3 - p1, p4 - p1, p3 - p2, p4 - p2

    def unit_cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        c = np.cross(u, v)
        norm = np.linalg.norm(c, axis=-1, keepdims=True)
        return np.divide(c, norm, out=np.zeros_like(c), where=norm > 1e-15)

    n1, n2, n3, n4 = unit_cross(r13, r14), unit_cross(r14, r24), unit_cross(r24, r23), unit_cross(r23, r13)

    def asin_dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.arcsin(np.clip(np.sum(u * v, axis=-1), -1.0, 1.0))

    omega = asin_dot(n1, n2) + asin_dot(n2, n3) + asin_dot(n3, n4) + asin_dot(n4, n1)
    sign = np.sign(np.sum(np.cross(p4 - p3, p2 - p1) * r13, axis=-1))
    return float(np.sum(omega * sign) / (4.0 * np.pi))


def close_through_rim(handle: np.ndarray, depth: float, down: np.ndarray | None = None) -> np.ndarray:
    """A handle closed into a loop through the bag below its pins.

    Args:
        handle: (N, 3) vertices, outer pin first (m).
        depth: how far below the pins the closing edge runs (m), inside the bag body.
        down: (3,) unit "into the bag" direction; default world -z.
    Returns:
        (N + 2, 3) loop: the handle, then the inner pin and the outer pin pushed ``depth`` down.
    """
    down = np.array([0.0, 0.0, -1.0]) if down is None else np.asarray(down, float)
    handle = np.asarray(handle, float)
    return np.vstack([handle, handle[-1] + depth * down, handle[0] + depth * down])


def solid_angle(points: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Solid angle (sr) a closed loop subtends at each point, through its centroid fan of triangles.

    Summed per triangle (Van Oosterom & Strackee 1983). The value is continuous in the point
    and the loop except across the fan surface, where it jumps by 4 pi.

    Args:
        points: (P, 3) positions (m).
        loop: (K, 3) closed loop.
    Returns:
        (P,) solid angles.
    """
    loop = np.asarray(loop, float)
    centre = loop.mean(axis=0)
    a = (centre - points)[:, None, :]  # (P, 1, 3)
    b = loop[None] - points[:, None, :]  # (P, K, 3)
    c = np.roll(b, -1, axis=1)
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    numerator = np.sum(a * np.cross(b, c), axis=-1)
    denominator = (la * lb * lc + np.sum(a * b, axis=-1) * lc + np.sum(a * c, axis=-1) * lb
                   + np.sum(b * c, axis=-1) * la)
    return np.sum(2.0 * np.arctan2(numerator, denominator), axis=1)


def eye_crossings(start: np.ndarray, end: np.ndarray, loop: np.ndarray, loop_end: np.ndarray | None = None,
                  substeps: int = 8) -> np.ndarray:
    """Signed crossings of P points through the surface spanned by a closed loop over one step.

    The points move ``start -> end`` while the loop moves ``loop -> loop_end`` (default: it
    stays), both linearly over ``substeps`` sub-moves. A crossing is a 4 pi jump of the loop's
    :func:`solid_angle` at a point within a sub-move, so the loop sweeping over a resting point
    counts exactly like the point passing through the loop. The continuous change of the solid
    angle within one sub-move must stay below 2 pi (near the middle of a loop of radius R it
    changes by about 2 pi / R per metre of travel; faster moves need more substeps).

    Args:
        start, end: (P, 3) positions of P points at two consecutive steps (m).
        loop, loop_end: (K, 3) the closed loop at the same two steps.
        substeps: sub-moves the step is split into.
    Returns:
        (P,) int: net crossings, signed (+1 one way, -1 the other, 0 none).
    """
    start, end = np.asarray(start, float), np.asarray(end, float)
    loop = np.asarray(loop, float)
    loop_end = loop if loop_end is None else np.asarray(loop_end, float)
    total = np.zeros(len(start), dtype=int)
    previous = solid_angle(start, loop)
    for k in range(1, substeps + 1):
        w = k / substeps
        current = solid_angle((1.0 - w) * start + w * end, (1.0 - w) * loop + w * loop_end)
        change = current - previous
        continuous = (change + 2.0 * np.pi) % (4.0 * np.pi) - 2.0 * np.pi
        total += np.rint((change - continuous) / (4.0 * np.pi)).astype(int)
        previous = current
    return total


def _polyline_distance(point: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(S,) distance from ``point`` (3,) to each segment of a polyline (S + 1, 3)."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(np.sum((point - a) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-18), 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * ab - point, axis=1)


@dataclass(frozen=True)
class KnotObservation:
    """What the check sees at one control step (world frame, metres).

    Attributes:
        handles: ``{"left": (N, 3), "right": (N, 3)}`` handle vertices, outer pin first.
        finger_loops: per side, (K, 3) closed polygon through the index finger and thumb.
        fingertips: per side, (2, 3) index tip and thumb tip.
        closed: per side, whether the hand's pinch is closed (command above the grasp threshold).
        stretch: (2,) relative length change of the left and right handle.
        rim_height: z of the bag rim (m).
    """

    handles: dict[str, np.ndarray]
    finger_loops: dict[str, np.ndarray]
    fingertips: dict[str, np.ndarray]
    closed: dict[str, bool]
    stretch: np.ndarray
    rim_height: float


@dataclass
class KnotResult:
    """Outcome of an episode: first step each stage was reached (held), or None; diagnostics."""

    reached: dict[str, int | None] = field(default_factory=lambda: {s: None for s in STAGES})
    max_abs_linking: float = 0.0
    final_linking: float = 0.0
    max_stretch: float = 0.0
    steps: int = 0

    @property
    def success(self) -> bool:
        return self.reached["S4"] is not None

    @property
    def stage_reached(self) -> int:
        """Number of stages reached in order (0..4)."""
        return sum(1 for s in STAGES if self.reached[s] is not None)

    def to_dict(self) -> dict:
        return {"success": self.success, "stage_reached": self.stage_reached, "reached_step": dict(self.reached),
                "max_abs_linking": round(self.max_abs_linking, 4), "final_linking": round(self.final_linking, 4),
                "max_stretch": round(self.max_stretch, 4), "steps": self.steps}


class StagedKnotCheck:
    """Feed one :class:`KnotObservation` per control step with :meth:`update`; read :attr:`result`.

    Args:
        params: the ``knot`` params (mode, thresholds, hold steps).
    """

    def __init__(self, params: KnotParams):
        self.params = params
        self.result = KnotResult()
        self._run = {s: 0 for s in STAGES}
        self._previous: dict[str, np.ndarray] | None = None
        self._net_crossings = {h: None for h in SIDES}

    def _part(self, n_vertices: int, inner: bool) -> slice:
        split = int(np.ceil(self.params.inner_fraction * (n_vertices - 1)))
        return slice(split, n_vertices) if inner else slice(0, split + 1)

    def _hook_geometric(self, obs: KnotObservation, side: str, handle: str, inner: bool) -> bool:
        if not obs.closed[side]:
            return False
        verts = obs.handles[handle]
        part = verts[self._part(len(verts), inner)]
        tips = obs.fingertips[side].mean(axis=0)
        return bool(_polyline_distance(tips, part).min() <= self.params.hook_tolerance)

    def _hook_physical(self, obs: KnotObservation, side: str, handle: str, inner: bool, loop: np.ndarray) -> bool:
        if abs(linking_number(obs.finger_loops[side], loop)) <= self.params.link_threshold:
            return False
        verts = obs.handles[handle]
        centre = obs.finger_loops[side].mean(axis=0)
        nearest = int(np.argmin(np.linalg.norm(verts - centre, axis=1)))
        split = self._part(len(verts), True).start
        return (nearest >= split) == inner

    def _threaded_geometric(self, obs: KnotObservation, loops: dict[str, np.ndarray]) -> bool:
        if self._previous is not None:
            previous_loops = {h: close_through_rim(self._previous[h], self.params.rim_closure_depth) for h in SIDES}
            for handle, other in (("left", "right"), ("right", "left")):
                crossings = eye_crossings(self._previous[handle], obs.handles[handle], previous_loops[other],
                                          loops[other], self.params.crossing_substeps)
                self._net_crossings[handle] = (crossings if self._net_crossings[handle] is None
                                               else self._net_crossings[handle] + crossings)
        self._previous = {h: np.asarray(obs.handles[h], float).copy() for h in SIDES}
        return any(c is not None and bool(np.any(c != 0)) for c in self._net_crossings.values())

    def predicates(self, obs: KnotObservation) -> dict[str, bool]:
        """The four stage predicates at this step (not yet held or ordered); updates crossing history."""
        p = self.params
        loops = {h: close_through_rim(obs.handles[h], p.rim_closure_depth) for h in SIDES}
        lk = linking_number(loops["left"], loops["right"])
        self.result.max_abs_linking = max(self.result.max_abs_linking, abs(lk))
        self.result.final_linking = lk
        stretch = float(np.max(np.abs(obs.stretch)))
        self.result.max_stretch = max(self.result.max_stretch, stretch)
        if p.mode == "physical":
            s1 = abs(lk) > p.link_threshold
            s2 = self._hook_physical(obs, "right", "left", True, loops["left"])
            s3 = self._hook_physical(obs, "left", "right", False, loops["right"])
        else:
            s1 = self._threaded_geometric(obs, loops)
            s2 = self._hook_geometric(obs, "right", "left", True)
            s3 = self._hook_geometric(obs, "left", "right", False)
        tips = {s: obs.fingertips[s].mean(axis=0) for s in SIDES}
        separated = float(np.linalg.norm(tips["left"] - tips["right"])) >= p.separation
        s4 = s1 and s2 and s3 and separated and stretch <= p.max_stretch
        if p.mode == "physical" and s4:
            dist = np.linalg.norm(obs.handles["left"][:, None] - obs.handles["right"][None], axis=-1)
            i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
            crossing = 0.5 * (obs.handles["left"][i] + obs.handles["right"][j])
            s4 = bool(crossing[2] - obs.rim_height <= p.crossing_height)
        return {"S1": bool(s1), "S2": bool(s1 and s2), "S3": bool(s1 and s3), "S4": bool(s4)}

    def update(self, obs: KnotObservation) -> dict[str, bool]:
        """Advance one control step; returns which stages are reached so far (held and in order)."""
        step = self.result.steps
        flags = self.predicates(obs)
        previous_reached = True
        for stage in STAGES:
            self._run[stage] = self._run[stage] + 1 if flags[stage] else 0
            if (self.result.reached[stage] is None and previous_reached
                    and self._run[stage] >= self.params.hold_steps):
                self.result.reached[stage] = step
            previous_reached = self.result.reached[stage] is not None
        self.result.steps = step + 1
        return {s: self.result.reached[s] is not None for s in STAGES}


def check_episode(observations: list[KnotObservation], params: KnotParams) -> KnotResult:
    """Run the staged check over a whole episode's observations (one per control step)."""
    check = StagedKnotCheck(params)
    for obs in observations:
        check.update(obs)
    return check.result
