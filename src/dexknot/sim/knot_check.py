"""Success of a knot: the staged check shared by the expert, the evaluation and the tests.

Topology. The Gauss linking number of two closed polylines is computed with the exact
per-segment-pair solid-angle formula of Klenin & Langowski (2000), vectorised over all
segment pairs. Each handle is closed into a loop through the bag rim below it
(:func:`close_through_rim`). Two handles of one bag closed that way have Lk = 0 in every
physical state (a knot of them is a tangle that slides, not a link), so the linking number
is no success test: it is the *passage* test. An untied start has Lk = 0, and a change of
Lk by more than ``knot.link_threshold`` during an episode means a rope passed through the
other rope, a pin or the bag: the episode ends as unstable.

Success (S4) = the knot holds at the end of the episode: :func:`dexknot.sim.knot_tug.tug_test` on
a copy of the last state (hands released, handles pulled apart) finds the handles still
interlocked. The episode loop also tries the tug every ``knot.tug_every`` steps while the staged
predicates claim a knot (``knot.tug_from``: S1 = threaded and holding, no handle stretched past
``knot.max_stretch``; S3 = S1-S3 reached and holding and the hands at least ``knot.separation``
apart as well): S4's step is the first of the run of held tugs that lasts to the end. A state
that holds a tug and is undone later (a bight threaded, then pulled back out) is no success. The staged S1-S3 are diagnostics (per-stage reach), each held
for ``knot.hold_steps`` steps and counted only after the previous stage:

- S1 threaded: a vertex of one handle has crossed the other handle's eye (the surface its
  closed loop spans) a net nonzero number of times, counted in their relative motion
  (:func:`eye_crossings`: the eye moving over a vertex crosses it as well).
- S2 right hook on the left handle's inner part, S1 still holding: the right pinch holds a
  rope (its grasp weld is active) and the left handle's inner part is in that grip: a held
  vertex of it, or within ``knot.hook_tolerance`` of the pinch (the scripted expert hooks the
  left inner leg with the bight of the right handle it holds).
- S3 left hook on the right handle's outer part, S1 still holding: the left pinch's weld
  holds a vertex of the right handle's outer part.

Inner/outer part: handle vertices are in simulation order (outer pin = 0); a vertex at rest
fraction >= ``knot.inner_fraction`` is on the inner part.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Protocol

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
    and the loop except across the fan surface, where it jumps by 4 pi. Leading batch axes
    (``...``, e.g. the sub-moves of :func:`eye_crossings`) are computed in one go, each batch
    element bitwise as on its own.

    Args:
        points: (..., P, 3) positions (m).
        loop: (..., K, 3) closed loop.
    Returns:
        (..., P) solid angles.
    """
    loop = np.asarray(loop, float)
    points = np.asarray(points, float)
    centre = loop.mean(axis=-2)
    # Per coordinate planes (..., P, K): the arithmetic of vectors (..., 3) with their dot and
    # cross products written out, in the order np.sum, np.linalg.norm and np.cross use.
    a = [(centre[..., None, i] - points[..., i])[..., None] for i in range(3)]  # (..., P, 1)
    b = [loop[..., None, :, i] - points[..., :, None, i] for i in range(3)]  # (..., P, K)
    c = [np.roll(v, -1, axis=-1) for v in b]

    def dot(u: list[np.ndarray], v: list[np.ndarray]) -> np.ndarray:
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    la, lb, lc = (np.sqrt(dot(v, v)) for v in (a, b, c))
    cross = [b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0]]
    numerator = dot(a, cross)
    denominator = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
    return np.sum(2.0 * np.arctan2(numerator, denominator), axis=-1)


def eye_crossings(start: np.ndarray, end: np.ndarray, loop: np.ndarray, loop_end: np.ndarray | None = None,
                  substeps: int = 8) -> np.ndarray:
    """Signed crossings of P points through the surface spanned by a closed loop over one step.

    The points move ``start -> end`` while the loop moves ``loop -> loop_end`` (default: it
    stays), both linearly over ``substeps`` sub-moves. A crossing is a 4 pi jump of the loop's
    :func:`solid_angle` at a point within a sub-move, so the loop sweeping over a resting point
    counts exactly like the point passing through the loop. The continuous change of the solid
    angle within one sub-move must stay below 2 pi (near the middle of a loop of radius R it
    changes by about 2 pi / R per metre of travel; faster moves need more substeps). The
    sub-moves' solid angles are one batched :func:`solid_angle` (the knot check runs this
    every control step).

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
    w = (np.arange(1, substeps + 1) / substeps)[:, None, None]
    points = np.concatenate([start[None], (1.0 - w) * start + w * end])
    loops = np.concatenate([loop[None], (1.0 - w) * loop + w * loop_end])
    change = np.diff(solid_angle(points, loops), axis=0)  # (substeps, P)
    continuous = (change + 2.0 * np.pi) % (4.0 * np.pi) - 2.0 * np.pi
    return np.rint((change - continuous) / (4.0 * np.pi)).astype(int).sum(axis=0)


@dataclass(frozen=True)
class RopeCrossing:
    """Two rope segments whose centrelines passed through each other between two samples of a motion."""

    sample: int  # the crossing happened between samples ``sample`` and ``sample + 1``
    segment_a: tuple[int, int]  # (rope, segment): segment i joins vertices i and i + 1
    segment_b: tuple[int, int]
    fraction: tuple[float, float]  # where along each segment (0..1) they met

    def describe(self, ropes: tuple[str, ...]) -> str:
        (ra, ia), (rb, ib) = self.segment_a, self.segment_b
        return (f"the {ropes[ra]} handle (segment {ia}) passed through the {ropes[rb]} handle (segment {ib}) "
                f"between physics substeps {self.sample} and {self.sample + 1}")


def rope_crossings(path: np.ndarray, tolerance: float) -> list[RopeCrossing]:
    """Centreline crossings of open ropes along a finely sampled motion: passages the linking number misses.

    Two centrelines cross when the signed volume ``((b0 - a0) . (a1 - a0) x (b1 - b0))`` of a pair
    of segments changes sign and, at that (linearly interpolated) instant, the segments touch:
    they became coplanar through an intersection, not beside or past an end of each other. Ropes
    of nonzero thickness in contact keep their centrelines a diameter apart, so any such event is
    a rope passing through a rope. The linking number of the
    rim-closed loops (the per-control-step passage test) misses a doubled bight that crosses a rope
    with both legs within one control step (+1 then -1); this test does not, given samples close
    enough in time that each segment moves about linearly between two of them (physics substeps).

    Only pairs of different ropes are tested: the world's handles do not collide with themselves
    (``selfcollide="none"``, a cost choice), so a handle's two legs may pass through each other,
    which changes neither handle's linking with the other nor what the tug can hold.

    Args:
        path: (S + 1, R, N, 3) the vertices of R ropes (N each, in order) at S + 1 instants, metres.
        tolerance: largest distance (m) of the two segments at the interpolated coplanar instant
            for it to count (the interpolation's error; far below a rope's diameter).
    Returns:
        Every crossing found, in sample order.
    """
    path = np.asarray(path, float)
    samples, ropes, n, _ = path.shape
    if samples < 2 or n < 2:
        return []
    starts = path[:, :, :-1].reshape(samples, ropes * (n - 1), 3)  # (S+1, G, 3)
    ends = path[:, :, 1:].reshape(samples, ropes * (n - 1), 3)
    rope_of, index_of, first, second = _rope_pairs(ropes, n - 1)
    # Only pairs that can touch in this motion: a segment stays within its vertices' largest excursion
    # from sample 0, so two that meet were at most the sum of theirs (plus the tolerance) apart there.
    excursion = np.linalg.norm(path - path[:1], axis=-1).max(axis=0)  # (R, N)
    segment_excursion = np.maximum(excursion[:, :-1], excursion[:, 1:]).reshape(-1)
    _, _, distance = _segment_closest(starts[0, first], ends[0, first] - starts[0, first], starts[0, second],
                                      ends[0, second] - starts[0, second])
    near = distance <= segment_excursion[first] + segment_excursion[second] + tolerance
    first, second = first[near], second[near]
    a0, b0 = starts[:, first], starts[:, second]  # (S+1, pairs, 3)
    da, db = ends[:, first] - a0, ends[:, second] - b0
    volume = np.einsum("spk,spk->sp", b0 - a0, np.cross(da, db))
    positive = volume > 0  # a zero at a sample counts as the sign change reached there
    sample, pair = np.nonzero(positive[:-1] != positive[1:])
    v0, v1 = volume[sample, pair], volume[sample + 1, pair]
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = np.where(v0 != v1, v0 / (v0 - v1), 0.0)[:, None]

    def at(x: np.ndarray) -> np.ndarray:
        return x[sample, pair] * (1 - tau) + x[sample + 1, pair] * tau

    s, t, distance = _segment_closest(at(a0), at(da), at(b0), at(db))
    found = []
    for c in np.flatnonzero(distance <= tolerance).tolist():  # coplanar through each other, not beside or past
        i, j = int(first[pair[c]]), int(second[pair[c]])
        found.append(RopeCrossing(int(sample[c]), (int(rope_of[i]), int(index_of[i])),
                                  (int(rope_of[j]), int(index_of[j])), (round(float(s[c]), 3), round(float(t[c]), 3))))
    return sorted(found, key=lambda c: c.sample)


@functools.lru_cache(maxsize=8)
def _rope_pairs(ropes: int, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rope and index of each of ``ropes * segments`` segments, and the (first, second) segment pairs of
    different ropes; cached: the episode loop asks for the same shape every control step."""
    rope_of = np.repeat(np.arange(ropes), segments)
    index_of = np.tile(np.arange(segments), ropes)
    first, second = np.triu_indices(ropes * segments, k=1)
    keep = rope_of[first] != rope_of[second]
    return rope_of, index_of, first[keep], second[keep]


def _segment_closest(a0: np.ndarray, da: np.ndarray, b0: np.ndarray,
                     db: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points ``a0 + s da``, ``b0 + t db`` of segment pairs (each (P, 3); s, t in [0, 1]) and distances (P,)."""
    r = a0 - b0
    aa, bb = np.einsum("pk,pk->p", da, da), np.einsum("pk,pk->p", db, db)
    ab, ar, br = np.einsum("pk,pk->p", da, db), np.einsum("pk,pk->p", da, r), np.einsum("pk,pk->p", db, r)
    denominator = aa * bb - ab * ab
    tiny = 1e-18
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denominator > tiny, np.clip((ab * br - bb * ar) / denominator, 0.0, 1.0), 0.0)
        t = np.where(bb > tiny, np.clip((ab * s + br) / bb, 0.0, 1.0), 0.0)
        s = np.where(aa > tiny, np.clip((ab * t - ar) / aa, 0.0, 1.0), 0.0)
    distance = np.linalg.norm(a0 + s[:, None] * da - b0 - t[:, None] * db, axis=1)
    return s, t, distance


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
        fingertips: per side, (2, 3) index tip and thumb tip.
        held: per side, the ``(handle, vertex)`` its grasp weld holds (vertex in simulation order,
            outer pin = 0), or None.
        stretch: (2,) relative length change of the left and right handle.
        motion: (S + 1, 2, N, 3) the left and right handle's vertices at every physics substep of
            the control step that led here (the last sample = ``handles``), for the rope-through-rope
            passage test (:func:`rope_crossings`); None: no motion known (the first step, a test).
    """

    handles: dict[str, np.ndarray]
    fingertips: dict[str, np.ndarray]
    held: dict[str, tuple[str, int] | None]
    stretch: np.ndarray
    motion: np.ndarray | None = None


@dataclass
class KnotResult:
    """Outcome of an episode: first step each stage was reached (held), or None; diagnostics.

    ``tug`` is the last tug's measurements (:class:`dexknot.sim.knot_tug.TugResult` as a dict),
    ``tugs`` how many were tried; ``passage`` names a rope passing through (Lk changed, or two
    centrelines crossed between physics substeps), if any.
    """

    reached: dict[str, int | None] = field(default_factory=lambda: {s: None for s in STAGES})
    initial_linking: float | None = None
    max_abs_linking: float = 0.0
    final_linking: float = 0.0
    max_stretch: float = 0.0
    steps: int = 0
    tugs: int = 0
    tug: dict | None = None
    passage: str | None = None

    @property
    def success(self) -> bool:
        return self.reached["S4"] is not None

    @property
    def stage_reached(self) -> int:
        """4 when the knot held, else the number of diagnostic stages S1-S3 reached in order (0..3)."""
        if self.success:
            return len(STAGES)
        return sum(1 for s in STAGES[:-1] if self.reached[s] is not None)

    def to_dict(self) -> dict:
        return {"success": self.success, "stage_reached": self.stage_reached, "reached_step": dict(self.reached),
                "max_abs_linking": round(self.max_abs_linking, 4), "final_linking": round(self.final_linking, 4),
                "max_stretch": round(self.max_stretch, 4), "steps": self.steps, "tugs": self.tugs,
                "tug": self.tug, "passage": self.passage}


class StagedKnotCheck:
    """Feed one :class:`KnotObservation` per control step with :meth:`update`; read :attr:`result`.

    The tug itself needs the simulator: the episode loop asks :meth:`tug_due` after each update
    and hands the outcome to :meth:`record_tug`.

    Args:
        params: the ``knot`` params (thresholds, hold steps, tug cadence).
    """

    def __init__(self, params: KnotParams):
        self.params = params
        self.result = KnotResult()
        self._run = {s: 0 for s in STAGES}
        self._previous: dict[str, np.ndarray] | None = None
        self._net_crossings = {h: None for h in SIDES}
        self._claimed = False
        self._last_tug: int | None = None
        self._held_since: int | None = None  # first step of the current run of held tugs
        self._finished = False

    def _split(self, n_vertices: int) -> int:
        """First vertex index of the inner part."""
        return int(np.ceil(self.params.inner_fraction * (n_vertices - 1)))

    def _holds_part(self, obs: KnotObservation, side: str, handle: str, inner: bool) -> bool:
        held = obs.held.get(side)
        if held is None or held[0] != handle:
            return False
        return (held[1] >= self._split(len(obs.handles[handle]))) == inner

    def _right_hook(self, obs: KnotObservation) -> bool:
        if obs.held.get("right") is None:
            return False
        if self._holds_part(obs, "right", "left", inner=True):
            return True
        verts = obs.handles["left"]
        part = verts[self._split(len(verts)):]
        tips = obs.fingertips["right"].mean(axis=0)
        return bool(_polyline_distance(tips, part).min() <= self.params.hook_tolerance)

    def _threaded(self, obs: KnotObservation, loops: dict[str, np.ndarray]) -> bool:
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
        """The diagnostic predicates at this step (not yet held or ordered) and ``claim`` (a tightened knot
        to try the tug on); updates the crossing history and the passage test."""
        p = self.params
        loops = {h: close_through_rim(obs.handles[h], p.rim_closure_depth) for h in SIDES}
        lk = linking_number(loops["left"], loops["right"])
        if self.result.initial_linking is None:
            self.result.initial_linking = lk
        elif self.result.passage is None and abs(lk - self.result.initial_linking) > p.link_threshold:
            self.result.passage = (f"a rope passed through a rope, pin or the bag at step {self.result.steps} "
                                   f"(linking number {self.result.initial_linking:+.2f} -> {lk:+.2f})")
        if self.result.passage is None and obs.motion is not None:
            crossings = rope_crossings(obs.motion, p.passage_tolerance)
            if crossings:
                self.result.passage = f"at step {self.result.steps}, {crossings[0].describe(SIDES)}"
        self.result.max_abs_linking = max(self.result.max_abs_linking, abs(lk))
        self.result.final_linking = lk
        stretch = float(np.max(np.abs(obs.stretch)))
        self.result.max_stretch = max(self.result.max_stretch, stretch)
        s1 = self._threaded(obs, loops)
        s2 = s1 and self._right_hook(obs)
        s3 = s1 and self._holds_part(obs, "left", "right", inner=False)
        tips = {s: obs.fingertips[s].mean(axis=0) for s in SIDES}
        separated = float(np.linalg.norm(tips["left"] - tips["right"])) >= p.separation
        if p.tug_from == "S1":
            claim = s1 and stretch <= p.max_stretch
        else:
            claim = s1 and s2 and s3 and separated and stretch <= p.max_stretch
        return {"S1": bool(s1), "S2": bool(s2), "S3": bool(s3), "claim": bool(claim)}

    def update(self, obs: KnotObservation) -> dict[str, bool]:
        """Advance one control step; returns which stages are reached so far (held and in order)."""
        step = self.result.steps
        flags = self.predicates(obs)
        previous_reached = True
        for stage in STAGES[:-1]:
            self._run[stage] = self._run[stage] + 1 if flags[stage] else 0
            if (self.result.reached[stage] is None and previous_reached
                    and self._run[stage] >= self.params.hold_steps):
                self.result.reached[stage] = step
            previous_reached = self.result.reached[stage] is not None
        self._claimed = self.result.reached[self.params.tug_from] is not None and flags["claim"]
        self.result.steps = step + 1
        return {s: self.result.reached[s] is not None for s in STAGES}

    def tug_due(self) -> bool:
        """Whether the episode loop should try the tug on the state just seen (a claim, at the cadence)."""
        if self._finished or not self._claimed:
            return False
        return self._last_tug is None or self.result.steps - 1 - self._last_tug >= self.params.tug_every

    def record_tug(self, tug: "TugOutcome") -> bool:
        """Take the outcome of a tug on the state of the last update (a held tug starts or extends a run)."""
        step = max(self.result.steps - 1, 0)
        self._last_tug = step
        self.result.tugs += 1
        self.result.tug = tug.to_dict()
        if not tug.holds:
            self._held_since = None
        elif self._held_since is None:
            self._held_since = step
        return bool(tug.holds)

    @property
    def tugged_last_step(self) -> bool:
        """Whether the state of the last update was just tugged (the final tug would repeat it)."""
        return self._last_tug is not None and self._last_tug == self.result.steps - 1

    def finish(self, tug: "TugOutcome | None") -> bool:
        """End the episode with the tug on its last state (None: that state was just tugged, by
        :meth:`record_tug`). Success = that tug held; S4 is the first step of the run of held tugs that
        lasts to the end, so a knot tied and then undone is no success. Returns success."""
        if tug is not None:
            self.record_tug(tug)
        self._finished = True
        self.result.reached["S4"] = self._held_since if self._last_tug is not None else None
        return self.result.success


class TugOutcome(Protocol):
    """What :meth:`StagedKnotCheck.record_tug` reads of a tug (:class:`dexknot.sim.knot_tug.TugResult`)."""

    holds: bool

    def to_dict(self) -> dict: ...


def check_episode(observations: list[KnotObservation], params: KnotParams) -> KnotResult:
    """Run the staged diagnostics over a whole episode's observations (one per control step; no tug)."""
    check = StagedKnotCheck(params)
    for obs in observations:
        check.update(obs)
    return check.result
