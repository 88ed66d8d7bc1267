"""The tug that decides a knot, and untied start states (dexknot.sim.knot_tug)."""

from __future__ import annotations

import dataclasses
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import mujoco
import numpy as np
import pytest

from dexknot.config import KnotParams, RobotParams, SynthFamilyParams, SynthParams
from dexknot.core.labels import DEFORMATION_LABELS
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import tug_world
from dexknot.sim.knot_tug import tug_test, untied_violation
from dexknot.sim.robot_world import _settled_world, build_robot_world
from tests.conftest import CATALOG

START_SEEDS = 200


def _world(catalog, deformation: str = "VC", seed: int = 5):
    return build_robot_world(catalog.bags["bag04"], deformation, SynthParams(catalog=str(CATALOG)), RobotParams(),
                             KnotParams(), np.random.default_rng(seed))


def test_free_handles_fly_apart_under_the_tug_and_the_episode_state_is_untouched(catalog) -> None:
    world = _world(catalog)
    qpos, contype = world.data.qpos.copy(), world.model.geom_contype.copy()
    result = tug_world(world, KnotParams())
    assert not result.holds and result.finite
    assert result.min_distance > 2 * KnotParams().tug_contact_distance
    np.testing.assert_array_equal(world.data.qpos, qpos)
    np.testing.assert_array_equal(world.model.geom_contype, contype)


def test_handles_clasped_together_stay_in_contact_under_the_tug(catalog) -> None:
    # A constructed interlock: the right grasp weld retargeted to bind the two apexes (a clasp the
    # tug does not release, since only the hands' equalities are turned off).
    world = _world(catalog)
    m, d = world.model, world.data
    clasp = world.grasps.eq["right"]
    m.eq_obj1id[clasp] = m.body("handle_left_12").id
    m.eq_obj2id[clasp] = m.body("handle_right_12").id
    m.eq_data[clasp, :] = 0.0
    m.eq_data[clasp, 6] = 1.0  # identity relative orientation
    m.eq_data[clasp, 10] = 0.0
    d.eq_active[clasp] = 1
    for _ in range(200):
        mujoco.mj_step(m, d)
    knot = KnotParams()
    held = tug_test(m, d, world.rest_length, world.pose.rotation(), [world.grasps.eq["left"]], knot)
    assert held.holds and held.min_distance <= knot.tug_contact_distance
    # Released with the hands, the same clasp lets go and the handles separate.
    assert not tug_world(world, knot).holds


def _violation(args: tuple[str, int]) -> str | None:
    deformation, seed = args
    catalog = load_catalog(CATALOG)
    bags = ("bag04", "bag06", "bag07", "bag08", "bag01")
    bag = catalog.bags[bags[seed % len(bags)]]
    if deformation not in bag.deformations:
        bag = catalog.bags["bag04"]
    world = build_robot_world(bag, deformation, SynthParams(catalog=str(CATALOG)), RobotParams(), KnotParams(),
                              np.random.default_rng(seed))
    return untied_violation(world.model, world.data, KnotParams(), SynthParams().start)


@pytest.mark.slow
def test_every_start_state_of_every_deformation_is_untied_and_settled() -> None:
    jobs = [(label, seed) for label in DEFORMATION_LABELS for seed in range(START_SEEDS)]
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        violations = [(job, v) for job, v in zip(jobs, pool.map(_violation, jobs, chunksize=20)) if v is not None]
    assert violations == []


def test_a_generator_that_overlaps_the_arches_is_refused_by_name(catalog) -> None:
    # The TF family as it was (20-35 deg inward lean): the two arches overlap at the centre.
    synth = SynthParams(catalog=str(CATALOG))
    overlapping = dataclasses.replace(synth.deformation, TF=SynthFamilyParams(
        section="ribbon", tilt_deg=[-60.0, -40.0], lean_deg=[20.0, 35.0], twist_deg=[50.0, 90.0]))
    synth = dataclasses.replace(synth, deformation=overlapping)
    reasons = []
    for seed in range(8):
        world = _settled_world(catalog.bags["bag04"], "TF", synth, RobotParams(), np.random.default_rng(seed))
        reasons.append(untied_violation(world.model, world.data, KnotParams(), synth.start))
    refused = [r for r in reasons if r is not None]
    assert len(refused) >= 4
    assert all(any(word in r for word in ("linked", "eye", "interpenetrate", "settled")) for r in refused)
