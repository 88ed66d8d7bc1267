"""Mechanical checks of the handles in a MuJoCo state: the tug that decides a knot, and untied starts.

:func:`tug_test` is what success means (DESIGN.md "Success of a knot"): on a *copy* of the
state, both hands let go (their grasp equalities off) and stop colliding, and each handle is
pulled at its ``knot.tug_fraction`` vertex away from the other handle, outward along the bag's
y axis and ``knot.tug_elevation_deg`` up, by ``knot.tug_force`` for ``knot.tug_seconds``. Free
handles then fly apart; interlocked handles stay in contact at the clasp. They are interlocked
if, away from the pins (``knot.tug_pin_exclusion`` of each handle), some vertex of one is within
``knot.tug_contact_distance`` of a vertex of the other, and neither handle tore (stretch above
``knot.max_stretch``) nor blew up. The episode's own state is never changed.

:func:`untied_violation` says why a settled start state is not untied and physical, or None:
the rim-closed handle loops are linked, a handle passes through the other's eye, the handles
interpenetrate, or a handle is still moving.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from dexknot.config import KnotParams, SynthStartParams
from dexknot.sim.bag_model import HANDLES
from dexknot.sim.keypoints import polyline_length
from dexknot.sim.knot_check import close_through_rim, eye_crossings, linking_number

# Geoms that stay in contact during the tug: the bag holds the pins, the table holds the bag.
_TUG_COLLIDERS = ("bag_body", "table", "floor")
# Sub-moves per handle segment when testing whether a handle passes through the other's eye.
_EYE_SUBSTEPS = 16
# Physics steps over which a settled start's handle speed is measured (on a copy).
_SPEED_STEPS = 10


@dataclass(frozen=True)
class TugResult:
    """Outcome of one tug: ``holds``, the closest approach of the handles away from their pins after
    the pull (m), the distance between the pulled vertices (m), the worst stretch, and whether the
    state stayed finite."""

    holds: bool
    min_distance: float
    pulled_distance: float
    max_stretch: float
    finite: bool
    confirm: "TugResult | None" = None  # the repeated, gentler tug when the first one held

    def to_dict(self) -> dict:
        out = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items() if k != "confirm"}
        if self.confirm is not None:
            out["confirm"] = self.confirm.to_dict()
        return out


def flex_vertex_rows(model: mujoco.MjModel, handle: str) -> slice:
    """The rows of ``data.flexvert_xpos`` holding a handle's vertices, outer pin first."""
    flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"handle_{handle}")
    adr, num = int(model.flex_vertadr[flex]), int(model.flex_vertnum[flex])
    return slice(adr, adr + num)


def flex_vertices(model: mujoco.MjModel, data: mujoco.MjData, handle: str) -> np.ndarray:
    """(N, 3) world positions of a handle's vertices, outer pin first (m)."""
    return data.flexvert_xpos[flex_vertex_rows(model, handle)].copy()


def handle_separation(left: np.ndarray, right: np.ndarray, pin_exclusion: float) -> float:
    """Closest approach (m) of two handles' vertices, leaving out ``pin_exclusion`` of each at each pin."""
    cut = int(np.ceil(pin_exclusion * (len(left) - 1)))
    a, b = left[cut:len(left) - cut], right[cut:len(right) - cut]
    return float(np.linalg.norm(a[:, None] - b[None], axis=-1).min())


def tug_test(model: mujoco.MjModel, data: mujoco.MjData, rest_length: dict[str, float], bag_rotation: np.ndarray,
             hand_equalities: list[int], knot: KnotParams, out: mujoco.MjData | None = None) -> TugResult:
    """Release the hands and pull the handles apart on a copy of ``data``, confirmed by a second tug if it held.

    Arguments as :func:`pull_apart`; ``out`` holds the state after the first tug.
    """
    first = pull_apart(model, data, rest_length, bag_rotation, hand_equalities, knot, knot.tug_force, knot.tug_seconds,
                       out)
    if not first.holds:
        return first
    confirm = pull_apart(model, data, rest_length, bag_rotation, hand_equalities, knot, knot.tug_confirm_force,
                         knot.tug_confirm_seconds)
    return dataclasses.replace(first, holds=confirm.holds, confirm=confirm)


def pull_apart(model: mujoco.MjModel, data: mujoco.MjData, rest_length: dict[str, float], bag_rotation: np.ndarray,
               hand_equalities: list[int], knot: KnotParams, force: float, seconds: float,
               out: mujoco.MjData | None = None) -> TugResult:
    """One tug: release the hands and pull each handle apart with ``force`` (N) for ``seconds`` on a copy of ``data``.

    Args:
        model, data: the world and its current state (``data`` is only read; ``model``'s collision
            bits are changed for the tug and restored).
        rest_length: per handle, rest arc length (m).
        bag_rotation: (3, 3) bag frame to world.
        hand_equalities: ids of the equalities by which hands hold handles (turned off in the copy).
        knot: the ``knot`` params.
        out: where to run the tug (left holding the pulled state, for pictures); default a new copy.
    """
    copy = mujoco.MjData(model) if out is None else out
    mujoco.mj_copyData(copy, model, data)
    contype, conaffinity = model.geom_contype.copy(), model.geom_conaffinity.copy()
    keep = [model.geom(name).id for name in _TUG_COLLIDERS if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0]
    hands_off = np.setdiff1d(np.arange(model.ngeom), keep)
    try:
        model.geom_contype[hands_off] = 0
        model.geom_conaffinity[hands_off] = 0
        copy.eq_active[hand_equalities] = 0
        copy.xfrc_applied[:] = 0.0
        elevation = np.radians(knot.tug_elevation_deg)
        pulled = {}
        for handle, outward in (("left", 1.0), ("right", -1.0)):
            n = len(flex_vertices(model, copy, handle))
            vertex = int(np.clip(np.rint(knot.tug_fraction * (n - 1)), 1, n - 2))
            body = model.body(f"handle_{handle}_{vertex}").id
            direction = bag_rotation @ np.array([0.0, outward * np.cos(elevation), np.sin(elevation)])
            copy.xfrc_applied[body, :3] = force * direction
            pulled[handle] = vertex
        for _ in range(int(round(seconds / model.opt.timestep))):
            mujoco.mj_step(model, copy)
    finally:
        model.geom_contype[:] = contype
        model.geom_conaffinity[:] = conaffinity
    finite = bool(np.all(np.isfinite(copy.qpos)) and np.all(np.isfinite(copy.qvel)))
    handles = {h: flex_vertices(model, copy, h) for h in HANDLES}
    if not finite:
        return TugResult(False, float("nan"), float("nan"), float("nan"), False)
    stretch = max(abs(polyline_length(handles[h]) / rest_length[h] - 1.0) for h in HANDLES)
    separation = handle_separation(handles["left"], handles["right"], knot.tug_pin_exclusion)
    pulled_distance = float(np.linalg.norm(handles["left"][pulled["left"]] - handles["right"][pulled["right"]]))
    holds = separation <= knot.tug_contact_distance and stretch <= knot.max_stretch
    return TugResult(bool(holds), separation, pulled_distance, float(stretch), True)


def handle_penetration(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Deepest penetration (m, >= 0) among the current contacts between the two handle flexes."""
    flexes = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"handle_{h}") for h in HANDLES}
    deepest = 0.0
    for i in range(data.ncon):
        contact = data.contact[i]
        if {int(contact.flex[0]), int(contact.flex[1])} == flexes:
            deepest = max(deepest, -float(contact.dist))
    return deepest


def handle_speed(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Fastest handle vertex (m/s) over the next ``_SPEED_STEPS`` physics steps, simulated on a copy.

    Measured by displacement: the rods' vertex bodies spin about their own axes without the
    rope moving, so body velocities overstate how far a settled rope is from rest.
    """
    copy = mujoco.MjData(model)
    mujoco.mj_copyData(copy, model, data)
    before = np.concatenate([flex_vertices(model, copy, h) for h in HANDLES])
    for _ in range(_SPEED_STEPS):
        mujoco.mj_step(model, copy)
    after = np.concatenate([flex_vertices(model, copy, h) for h in HANDLES])
    with np.errstate(invalid="ignore"):
        speed = np.linalg.norm(after - before, axis=1).max() / (_SPEED_STEPS * model.opt.timestep)
    return float(speed) if np.isfinite(speed) else float("inf")


def threads_eye(handle: np.ndarray, other_loop: np.ndarray) -> bool:
    """Whether the open handle polyline (N, 3) passes through the surface spanned by ``other_loop``."""
    crossings = eye_crossings(handle[:-1], handle[1:], other_loop, substeps=_EYE_SUBSTEPS)
    return bool(np.any(crossings != 0))


def handle_through_eye(model: mujoco.MjModel, data: mujoco.MjData, knot: KnotParams) -> str | None:
    """The handle that lies through the other's rim-closed eye in this state ("left" or "right"), or None.

    Pure geometry, no physics: the knot check's validation suite reads it as a second opinion
    beside the tug (a bight that has left the eye cannot be interlocked).
    """
    handles = {h: flex_vertices(model, data, h) for h in HANDLES}
    loops = {h: close_through_rim(handles[h], knot.rim_closure_depth) for h in HANDLES}
    threaded = _threaded_pair(handles, loops)
    return threaded[0] if threaded else None


def _threaded_pair(handles: dict[str, np.ndarray], loops: dict[str, np.ndarray]) -> tuple[str, str] | None:
    """(handle, other) for the first handle lying through the other's rim-closed loop, or None."""
    for handle, other in (("left", "right"), ("right", "left")):
        if threads_eye(handles[handle], loops[other]):
            return handle, other
    return None


def untied_violation(model: mujoco.MjModel, data: mujoco.MjData, knot: KnotParams,
                     start: SynthStartParams) -> str | None:
    """Why the settled state is not an untied, physical start (None if it is); see the module docstring."""
    handles = {h: flex_vertices(model, data, h) for h in HANDLES}
    loops = {h: close_through_rim(handles[h], knot.rim_closure_depth) for h in HANDLES}
    lk = linking_number(loops["left"], loops["right"])
    if abs(lk) > knot.link_threshold:
        return f"handles linked (Lk {lk:+.2f}): one passes through the other"
    threaded = _threaded_pair(handles, loops)
    if threaded is not None:
        return f"the {threaded[0]} handle lies through the {threaded[1]} handle's eye"
    penetration = handle_penetration(model, data)
    if penetration > start.max_penetration:
        return f"handles interpenetrate by {penetration * 1000:.1f} mm > {start.max_penetration * 1000:.1f} mm"
    speed = handle_speed(model, data)
    if speed > start.max_speed:
        return f"not settled: a handle vertex moves at {speed:.2f} m/s > {start.max_speed} m/s"
    return None
