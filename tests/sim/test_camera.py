"""The head camera's one-pass frames (no labels) equal the two-pass frames bitwise."""

from __future__ import annotations

import mujoco
import numpy as np

import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco is imported)
from dexknot.config import KnotParams, RobotParams, SynthParams
from dexknot.core.joints import joint_slice
from dexknot.robot.model import home_posture
from dexknot.sim.camera import LABEL_BAG, HeadCamera
from dexknot.sim.catalog import load_catalog
from dexknot.sim.robot_world import build_robot_world
from tests.conftest import CATALOG


def test_one_lit_pass_gives_the_rgb_and_depth_of_the_two_pass_frame() -> None:
    synth = SynthParams(catalog=str(CATALOG))
    world = build_robot_world(load_catalog(CATALOG).bags["bag01"], "VC", synth, RobotParams(), KnotParams(),
                              np.random.default_rng(5))
    # The right hand over the bag: occlusion edges between robot, bag and table in the depth image.
    state = home_posture(RobotParams())
    state[joint_slice("right", "arm").start + 1] += 0.5
    world.robot.set_qpos(world.data, state)
    mujoco.mj_forward(world.model, world.data)
    camera = HeadCamera(world.model, "head", synth.world.zfar)
    try:
        two = camera.render(world.data)
        one = camera.render(world.data, labels=False)
        again = camera.render(world.data)
    finally:
        camera.close()
    assert one.labels is None
    assert (two.labels == LABEL_BAG).sum() > 1000 and (two.depth > 0).mean() > 0.5
    np.testing.assert_array_equal(one.rgb, two.rgb)
    np.testing.assert_array_equal(one.depth, two.depth)
    # Rendering without labels leaves the camera's segmentation pass as it was.
    np.testing.assert_array_equal(again.labels, two.labels)
    np.testing.assert_array_equal(again.rgb, two.rgb)
