"""A labelled validation suite for the knot check: cases of known truth through the evaluation's episode loop.

Every case is an episode of :func:`dexknot.sim.episode.simulate_episode` (the loop the
expert demonstrations, the evaluation and the runtime's simulated client use, with the same knot
check and tug), from seeded, untied start states in every deformation state. Families:

Negatives (must never count as a knot):

- ``still``: the robot holds its initial posture.
- ``random``: uniform random joint targets within the limits, a new one every ``random_hold_steps``,
  random pinch closures.
- ``threaded_released``: the expert threads the right bight through the left eye, then both hands let go.
- ``threaded_pulled_back``: the expert threads, pulls the bight back out the way it came, lets go.
- ``hooks_without_threading``: the right pinch takes the left inner part and the left pinch the right
  outer part (both hooks of the task), with no threading, then both pull apart.
- ``own_handle_holds``: each hand pinches its *own* handle next to the other handle's hook point and
  pulls, as in the case that fooled the proximity hooks.
- ``constructed_unwrapped``: the control of ``constructed`` (below): the ideal hands thread the bight
  and take it back out of the eye instead of over the apex, then the same pull-back and release.

Episodes that blow up or let a rope pass through are negatives of every family by construction
(success needs stable physics); they are counted per family as ``unstable``.

The families that thread and then undo it (:data:`UNTHREADING_FAMILIES`) are negatives only if the
bight did leave the eye: one whose last state still has a handle through the other's eye
(:func:`dexknot.sim.knot_tug.handle_through_eye`, geometry without physics) did not do what its family
says, and is *unlabelled*: it is left out of the confusion matrix, counted as ``unlabelled`` and always
pictured. In this world a bight left lying through the leaned eye is the clasp itself (it holds the
tug like the expert's clasps, also under a sustained pull: docs/knot_check.md).

Positives: ``expert``, the scripted expert's full episode in the demonstrated states, labelled a
knot when its plan ran to the end of the pull with stable physics, the staged predicates of its
plan reached (:func:`expert_stages`: S1-S3 for ``thread_hook``, S1 for ``clasp``; the expert believes
it tied one) and a handle still through the other's eye at the end (a plan that ran but left the
handles apart tied nothing); ``constructed``, the robot holds still while ideal hands tie the
two handles in a clasp and let go (:mod:`dexknot.evaluation.constructed_knot`), labelled a knot when
it ran to the end with stable physics and a handle through the other's eye. What a positive family
vouches for is then verified by other pulls than the check's own tug (:func:`verify_knot`,
``check_knots.label_pulls``: other directions, forces, durations and pulled vertices): the case is a
knot only if a majority of them hold, because a bight lying through an eye is not yet a knot (it may
come apart under every pull). A vouched case the pulls reject is a negative, counted as
``label_rejected`` and always pictured. The report gives the
confusion matrix per family and a contact sheet of final frames, each beside the state after its tug,
with the verdict written on it; every case the check and the label disagree on, every unlabelled
one and the first knot of each positive family are on it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np

from dexknot.config import CheckKnotsParams, ExpertParams, ExpertScriptParams, KnotParams, RobotParams, SynthParams
from dexknot.config.evaluation import KNOT_CONSTRUCTED_FAMILIES, KNOT_POSITIVE_FAMILIES, LabelPullsParams
from dexknot.core.joints import JOINT_LIMITS, SIDES, joint_slice
from dexknot.core.parallel import run_tasks
from dexknot.evaluation.constructed_knot import ConstructedKnot
from dexknot.robot.model import hand_command
from dexknot.sim.camera import HeadCamera
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import ExpertCommander, StepObservation, pull_world, simulate_episode, tug_world
from dexknot.sim.expert import PLAN_STAGES, ScriptedExpert, Segment
from dexknot.sim.keypoints import point_at_fraction
from dexknot.sim.knot_tug import TugResult, handle_through_eye
from dexknot.sim.robot_world import RobotWorld

log = logging.getLogger(__name__)

# A scripted case's pull: how far each hand moves outward (bag y) and up once it holds (m).
_PULL_APART = np.array([0.0, 0.12, 0.08])
# Negative families that thread the bight and then undo it: a negative only once the bight has left the eye.
UNTHREADING_FAMILIES = ("threaded_released", "threaded_pulled_back", "constructed_unwrapped")


@dataclass(frozen=True)
class Case:
    """One labelled episode: family, bag, deformation state, index (seeds), control steps."""

    family: str
    bag_id: str
    deformation: str
    index: int
    steps: int

    @property
    def name(self) -> str:
        return f"{self.family}_{self.bag_id}_{self.deformation}_{self.index:03d}"

    def seed(self, root: int) -> np.random.SeedSequence:
        return np.random.SeedSequence([int(root), zlib.crc32(self.name.encode("utf-8"))])


class HoldStill:
    """Commands the posture the robot started in, every step."""

    def __init__(self, world: RobotWorld):
        self.world = world
        self.q = world.robot.qpos(world.data).copy()

    def command(self, observation: StepObservation) -> np.ndarray:
        return self.q

    def after_step(self, world: RobotWorld) -> None:
        pass


class RandomTargets:
    """Uniform random joint targets within the limits, each held for ``hold_steps``; random pinch closures."""

    def __init__(self, world: RobotWorld, rng: np.random.Generator, hold_steps: int):
        self.world, self.rng, self.hold_steps = world, rng, hold_steps
        self.target = world.robot.qpos(world.data).copy()

    def command(self, observation: StepObservation) -> np.ndarray:
        if observation.step % self.hold_steps == 0:
            self.target = self.rng.uniform(JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
            for side in SIDES:
                self.target[joint_slice(side, "hand")] = hand_command(float(self.rng.uniform(0.0, 1.2)))
        return self.target

    def after_step(self, world: RobotWorld) -> None:
        pass


class ScriptedCase(ScriptedExpert):
    """The expert's machinery (waypoints, IK, closure ramps, grasp intents) with a negative family's plan."""

    def __init__(self, world: RobotWorld, params, steps: int, rng: np.random.Generator, family: str):
        self.family = family
        super().__init__(world, params, steps, rng)

    def _outward(self, side: str) -> np.ndarray:
        sign = 1.0 if side == "left" else -1.0
        return self._bag(_PULL_APART * np.array([1.0, sign, 1.0]))

    def _pinch_and_pull(self, side: str, handle: str, fraction: float, t_grasp: int, close: int) -> list[Segment]:
        approach = np.asarray(self.params.approach, float)
        target = lambda: point_at_fraction(self.world.vertices(handle), fraction)  # noqa: E731
        n = self.steps
        return [Segment(t_grasp - close - 2, lambda: target() + self._bag(approach), 0.0, track=True, grasp=handle),
                Segment(t_grasp - close, target, 0.0, track=True),
                Segment(t_grasp, None, 1.0),
                Segment(min(n, t_grasp + (n - t_grasp) // 2), lambda: self.world.site(side, "pinch") + self._outward(side),
                        1.0),
                Segment(n, None, 1.0)]

    def _plan(self) -> dict[str, list[Segment]]:
        if self.family == "expert":
            return super()._plan()
        n = self.steps
        close = max(1, int(round(self.params.close_fraction * n)))
        if self.family in ("threaded_released", "threaded_pulled_back"):
            expert = super()._plan()
            # The expert's segments up to the push through the eye (right: index 4, left: the lift, index 3).
            right, left = expert["right"][:5], expert["left"][:4]
            t_thread = right[-1].end
            if self.family == "threaded_pulled_back":
                right.append(Segment(min(n - 2 * close, t_thread + 2 * close + 4), self._before_eye, 1.0))
            t_open = min(n - 1, right[-1].end + close)
            right += [Segment(t_open, None, 0.0), Segment(n, None, 0.0)]
            left += [Segment(t_open, None, 1.0), Segment(min(n, t_open + close), None, 0.0), Segment(n, None, 0.0)]
            return {"right": right, "left": left}
        t_grasp = max(close + 3, int(round(self.params.t_grasp * n)))
        p = self.params
        if self.family == "hooks_without_threading":
            return {"right": self._pinch_and_pull("right", "left", p.hook_fraction, t_grasp, close),
                    "left": self._pinch_and_pull("left", "right", p.left_grasp_fraction, t_grasp, close)}
        if self.family == "own_handle_holds":
            # Each pinch on its own handle at the rest fraction nearest the other handle's hook point.
            return {"right": self._pinch_and_pull("right", "right", p.hook_fraction, t_grasp, close),
                    "left": self._pinch_and_pull("left", "left", 1.0 - p.left_grasp_fraction, t_grasp, close)}
        raise ValueError(f"unknown scripted case family {self.family!r}")


class CaseCommander(ExpertCommander):
    """A :class:`ScriptedCase` as a commander (keeps the world for the contact sheet)."""

    def __init__(self, world: RobotWorld, params, steps: int, rng: np.random.Generator, family: str):
        self.expert = ScriptedCase(world, params, steps, rng, family)
        self.max_ik_error = 0.0
        self.world = world


def _factory(case: Case, script: ExpertScriptParams, check: CheckKnotsParams, control_rate: float):
    def make(world: RobotWorld, rng: np.random.Generator, camera) -> Any:
        if case.family == "still":
            return HoldStill(world)
        if case.family in KNOT_CONSTRUCTED_FAMILIES:
            variant = "knot" if case.family == "constructed" else "unwrapped"
            return ConstructedKnot(world, check.constructed, case.steps, control_rate, variant)
        if case.family == "random":
            commander = RandomTargets(world, rng, check.random_hold_steps)
        else:
            commander = CaseCommander(world, script, case.steps, rng, case.family)
        commander.world = world
        return commander

    return make


def plan_cases(check: CheckKnotsParams, catalog_path: str, expert_steps: int,
               constructed_steps: int | None = None) -> list[Case]:
    """Every case of the suite, bags taken in turn from ``check.bag_set`` within each state.

    Expert cases run ``expert_steps`` control steps (``expert.steps``: the demonstrations' length);
    constructed ones ``constructed_steps`` (default the same; the suite passes the plan's
    ``expert.script.plan_steps``, the length their construction was measured at).
    """
    catalog = load_catalog(catalog_path)
    bags = list(catalog.bag_ids(check.bag_set))
    cases = []
    for family in check.families:
        constructed = family in KNOT_CONSTRUCTED_FAMILIES
        positive = family in KNOT_POSITIVE_FAMILIES
        states = (check.constructed_deformations if constructed else
                  check.positive_deformations if positive else check.deformations)
        count = (check.constructed_per_deformation if constructed else check.positives_per_deformation if positive
                 else check.random_per_deformation if family == "random" else check.negatives_per_deformation)
        steps = (constructed_steps or expert_steps) if constructed else expert_steps if positive else check.steps
        for state in states:
            allowed = [b for b in bags if state in catalog.bags[b].deformations]
            for index in range(count):
                cases.append(Case(family, allowed[index % len(allowed)], state, index, steps))
    return cases


def _render(model: mujoco.MjModel, data: mujoco.MjData, zfar: float) -> np.ndarray:
    """The head camera's view with the robot's geoms hidden: the arms reaching over the bag would hide the handles."""
    robot = [g for g in range(model.ngeom) if model.body(int(model.geom_bodyid[g])).name.startswith(ROBOT_BODY_PREFIXES)]
    alpha = model.geom_rgba[robot, 3].copy()
    camera = HeadCamera(model, "head", zfar)
    try:
        model.geom_rgba[robot, 3] = 0.0
        return camera.render(data, labels=False).rgb
    finally:
        model.geom_rgba[robot, 3] = alpha
        camera.close()


# The robot's bodies (arms, hands) are named by side; the handles' vertex bodies are handle_<side>_<k>.
ROBOT_BODY_PREFIXES = ("left_", "right_")


def expert_stages(plan: str) -> tuple[str, ...]:
    """The staged predicates an expert episode of ``plan`` (``expert.script.plan``) passes when it tied its knot
    (:data:`dexknot.sim.expert.PLAN_STAGES`): requiring thread_hook's hooks of a clasp would report every clasp
    that holds as a false positive."""
    return PLAN_STAGES[plan]


def vouched_for(family: str, ran_to_end: bool, staged: bool, through_eye: str | None) -> bool:
    """Whether a positive family vouches for a knot: what its construction promises happened.

    Args:
        family: the case family (False for every negative family).
        ran_to_end: the episode ran all its steps with stable physics.
        staged: the staged predicates of the expert's plan were reached (:func:`expert_stages`).
        through_eye: the handle lying through the other's eye in the last state, or None.
    """
    if family == "constructed":
        # Tied by construction; S1-S3 are the robot's stages, not the ideal hands'.
        return bool(ran_to_end and through_eye)
    if family in KNOT_POSITIVE_FAMILIES:
        return bool(ran_to_end and staged and through_eye)
    return False


def case_label(family: str, ran_to_end: bool, staged: bool, through_eye: str | None,
               pulls_hold: bool = True) -> bool | None:
    """The truth of a case (None: unlabelled, see the module docstring).

    Arguments as :func:`vouched_for`; ``pulls_hold``: whether the label pulls (:func:`verify_knot`) found
    a knot, read only for a case its positive family vouches for.
    """
    if family == "constructed" or family in KNOT_POSITIVE_FAMILIES:
        return vouched_for(family, ran_to_end, staged, through_eye) and pulls_hold
    if family in UNTHREADING_FAMILIES and through_eye is not None:
        return None
    return False


def verify_knot(world: RobotWorld, knot: KnotParams, pulls: LabelPullsParams) -> list[TugResult]:
    """The label pulls on copies of the world's state: each as the check's tug (hands released, handles
    pulled apart, the same hold test) with its own force, duration, elevation and pulled vertex."""
    return [pull_world(world, dataclasses.replace(knot, tug_elevation_deg=elevation, tug_fraction=fraction), force,
                       seconds)
            for force, seconds, elevation, fraction in zip(pulls.force_n, pulls.seconds, pulls.elevation_deg,
                                                           pulls.fraction)]


def pulls_verdict(results: list[TugResult], quorum: float) -> bool:
    """True when more than ``quorum`` of the label pulls held (no pulls configured: True, the family's word)."""
    return not results or sum(r.holds for r in results) > quorum * len(results)


def run_case(case: Case, synth: SynthParams, script: ExpertScriptParams, robot: RobotParams, knot: KnotParams,
             check: CheckKnotsParams, seed: int, picture: bool) -> dict[str, Any]:
    """Simulate one case; its verdict, label, diagnostics (and, if ``picture``, the final and tugged frames)."""
    catalog = load_catalog(synth.catalog)
    start = time.perf_counter()
    episode = simulate_episode(catalog.bags[case.bag_id], case.deformation, synth, robot, knot, case.seed(seed),
                               _factory(case, script, check, robot.control_rate), case.steps, render=False,
                               record_images=False)
    knot_result = episode.knot
    world = episode.commander.world
    counted = bool(episode.unstable is None and knot_result.success)
    staged = all(knot_result.reached[s] is not None for s in expert_stages(script.plan))
    ran_to_end = episode.unstable is None and len(episode.action) == case.steps
    through_eye = handle_through_eye(world.model, world.data, knot) if episode.unstable is None else None
    vouched = vouched_for(case.family, ran_to_end, staged, through_eye)
    pulls = verify_knot(world, knot, check.label_pulls) if vouched else []
    label = case_label(case.family, ran_to_end, staged, through_eye, pulls_verdict(pulls, check.label_pulls.quorum))
    result = {"case": case.name, "family": case.family, "bag_id": case.bag_id, "deformation": case.deformation,
              "label": label, "counted": counted, "unstable": episode.unstable, "ran_to_end": ran_to_end,
              "staged": staged, "through_eye": through_eye, "vouched": vouched,
              "label_pulls": [p.to_dict() for p in pulls] if vouched else None,
              "label_pulls_held": sum(p.holds for p in pulls) if vouched else None, "knot": knot_result.to_dict(),
              "start_rejections": episode.start_rejections,
              "steps": len(episode.action), "seconds": round(time.perf_counter() - start, 3)}
    if picture:
        tugged = mujoco.MjData(world.model)
        tug_world(world, knot, out=tugged)
        result["frames"] = (_render(world.model, world.data, synth.world.zfar),
                            _render(world.model, tugged, synth.world.zfar))
    return result


def run_suite(check: CheckKnotsParams, synth: SynthParams, expert: ExpertParams, robot: RobotParams, knot: KnotParams,
              seed: int, progress: bool = True) -> list[dict[str, Any]]:
    """Run every case (``check.workers`` processes, 0 = one per core, or Ray: ``check.ray_address``), in plan order."""
    cases = plan_cases(check, synth.catalog, expert.steps, expert.script.plan_steps)
    rng = np.random.default_rng(seed)
    pictured = set(rng.choice(len(cases), size=min(check.sheet_cases, len(cases)), replace=False).tolist())
    # The sheet shows every family: the first case of each is always pictured.
    first = {}
    for index, case in enumerate(cases):
        first.setdefault(case.family, index)
    pictured |= set(first.values())
    jobs = [(case, synth, expert.script, robot, knot, check, seed, index in pictured) for index, case in enumerate(cases)]
    results = run_tasks(run_case, jobs, workers=check.workers, ray_address=check.ray_address, desc="check-knots",
                        unit="case", progress=progress)
    # Every disagreement, every unlabelled case and the first knot of each positive family go on the
    # contact sheet: rerun (seeded, so the same episode) with their pictures.
    first_knots = {}
    for index, r in enumerate(results):
        if r["label"] and r["counted"]:
            first_knots.setdefault(r["family"], index)
    again = [i for i, r in enumerate(results) if "frames" not in r and (
        r["label"] is None or r["label"] != r["counted"] or _rejected(r) or i in first_knots.values())]
    if again:
        pictures = run_tasks(run_case, [jobs[i][:-1] + (True,) for i in again], workers=check.workers,
                             ray_address=check.ray_address, desc="check-knots pictures", unit="case", progress=progress)
        for i, result in zip(again, pictures):
            results[i] = result
    return results


def _rejected(row: dict[str, Any]) -> bool:
    """A case its positive family vouched for and the label pulls found no knot in."""
    return bool(row.get("vouched")) and row["label"] is False


def confusion(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Confusion matrix (tp, fp, tn, fn) per family and over all cases, with rates and the bar's verdict.

    ``label_rejected`` counts the vouched positives the label pulls turned into negatives;
    ``true_positive_rate_vouched`` is the rate over every vouched case, as if no pull had verified them.
    """

    def matrix(rows: list[dict[str, Any]]) -> dict[str, Any]:
        labelled = [r for r in rows if r["label"] is not None]
        tp = sum(r["label"] and r["counted"] for r in labelled)
        fp = sum(not r["label"] and r["counted"] for r in labelled)
        tn = sum(not r["label"] and not r["counted"] for r in labelled)
        fn = sum(r["label"] and not r["counted"] for r in labelled)
        unlabelled = [r for r in rows if r["label"] is None]
        return {"cases": len(rows), "tp": tp, "fp": fp, "tn": tn, "fn": fn,
                "unlabelled": len(unlabelled), "unlabelled_counted": sum(r["counted"] for r in unlabelled),
                "label_rejected": sum(_rejected(r) for r in rows),
                "unstable": sum(r["unstable"] is not None for r in rows),
                "passages": sum(r["knot"]["passage"] is not None for r in rows),
                "start_rejections": sum(r["start_rejections"] for r in rows)}

    families = {}
    for family in dict.fromkeys(r["family"] for r in results):
        rows = [r for r in results if r["family"] == family]
        families[family] = matrix(rows)
        families[family]["by_deformation"] = {
            state: matrix([r for r in rows if r["deformation"] == state])
            for state in dict.fromkeys(r["deformation"] for r in rows)}
    overall = matrix(results)
    negatives = overall["fp"] + overall["tn"]
    positives = overall["tp"] + overall["fn"]
    expert = [r for r in results if r["family"] == "expert"]
    rate = {"true_positive_rate": round(overall["tp"] / positives, 4)} if positives else {}
    vouched = [r for r in results if r.get("vouched")]
    if vouched:
        rate["true_positive_rate_vouched"] = round(sum(r["counted"] for r in vouched) / len(vouched), 4)
    return {"overall": overall, "negatives": negatives, "false_positives": overall["fp"], "positives": positives, **rate,
            "vouched_positives": len(vouched), "label_rejected": overall["label_rejected"],
            "expert_episodes": len(expert),
            "expert_knots": sum(r["counted"] for r in expert),
            "expert_full_plan": sum(r["ran_to_end"] and r["staged"] for r in expert),
            "expert_labelled_knots": sum(bool(r["label"]) for r in expert),
            "constructed_knots": sum(r["counted"] for r in results if r["family"] == "constructed"),
            "families": families}


def contact_sheet(results: list[dict[str, Any]], path: str | Path, columns: int = 4, width: int = 320) -> Path:
    """PNG of the pictured cases: final frame | after the tug, with family, state, label and verdict."""
    pictured = [r for r in results if "frames" in r]
    if not pictured:
        raise ValueError("no pictured cases for the contact sheet")
    tiles = []
    for r in pictured:
        final, tugged = (cv2.resize(f, (width // 2, int(f.shape[0] * (width // 2) / f.shape[1]))) for f in r["frames"])
        tile = np.concatenate([final, tugged], axis=1)
        banner = np.full((44, tile.shape[1], 3), 255, np.uint8)
        verdict = "KNOT" if r["counted"] else "no knot"
        wrong = r["label"] is not None and r["counted"] != r["label"]
        colour = (200, 120, 0) if r["label"] is None else (200, 0, 0) if wrong else (0, 120, 0)
        cv2.putText(banner, f"{r['family']} {r['bag_id']} {r['deformation']}", (4, 16), cv2.FONT_HERSHEY_SIMPLEX,
                    0.42, (0, 0, 0), 1, cv2.LINE_AA)
        truth = "unlabelled" if r["label"] is None else "knot" if r["label"] else "not a knot"
        if r.get("label_pulls_held") is not None:
            truth += f" (pulls {r['label_pulls_held']}/{len(r['label_pulls'])})"
        tug = r["knot"]["tug"] or {}
        tug = tug.get("confirm") or tug  # the confirming tug decides when the first one held
        extra = f" gap {tug['min_distance'] * 100:.1f} cm" if tug.get("min_distance") is not None else ""
        if r["unstable"]:
            extra = " unstable"
        cv2.putText(banner, f"truth: {truth} | check: {verdict}{extra}", (4, 36), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    colour, 1, cv2.LINE_AA)
        tiles.append(np.concatenate([banner, tile], axis=0))
    h, w = max(t.shape[0] for t in tiles), max(t.shape[1] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, w - t.shape[1]), (0, 0)), constant_values=255) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.full((h, w, 3), 255, np.uint8))
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    sheet = np.concatenate(rows, axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    os.replace(tmp, path)
    return path
