"""The head camera's one-pass frames (no labels) equal the two-pass frames bitwise, and frames do not depend on
llvmpipe's render thread count."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from dexknot.sim.camera import LABEL_BAG
from tests.conftest import REPO_ROOT


def test_one_lit_pass_gives_the_rgb_and_depth_of_the_two_pass_frame(robot_over_bag) -> None:
    camera, data = robot_over_bag.camera, robot_over_bag.world.data
    two = camera.render(data)
    one = camera.render(data, labels=False)
    again = camera.render(data)
    assert one.labels is None
    assert (two.labels == LABEL_BAG).sum() > 1000 and (two.depth > 0).mean() > 0.5
    np.testing.assert_array_equal(one.rgb, two.rgb)
    np.testing.assert_array_equal(one.depth, two.depth)
    # Rendering without labels leaves the camera's segmentation pass as it was.
    np.testing.assert_array_equal(again.labels, two.labels)
    np.testing.assert_array_equal(again.rgb, two.rgb)


# Run in a fresh interpreter: llvmpipe reads LP_NUM_THREADS once, when the first GL context is made.
_RENDER_ONE_FRAME = """
import sys
import numpy as np
import dexknot.sim
from dexknot.config import load_params
from dexknot.sim.camera import HeadCamera
from dexknot.sim.catalog import load_catalog
from dexknot.sim.robot_world import build_robot_world

params = load_params("params.yaml")
bag = load_catalog(params.evaluate.catalog).bags["bag04"]
world = build_robot_world(bag, "TF", params.synth, params.robot, params.knot, np.random.default_rng(0))
camera = HeadCamera(world.model, "head", params.synth.world.zfar)
frame = camera.render(world.data, labels=False)
np.savez(sys.argv[1], rgb=frame.rgb, depth=frame.depth)
"""


@pytest.mark.slow
def test_frames_are_the_same_bitwise_with_the_renderer_in_the_workers_own_thread(tmp_path) -> None:
    """The evaluation's workers render in their own thread (LP_NUM_THREADS=0) where they have one core each:
    the frame equals the one rendered with two helper threads, bit for bit."""
    frames = {}
    for count in ("0", "2"):
        out = tmp_path / f"frame_{count}.npz"
        subprocess.run([sys.executable, "-c", _RENDER_ONE_FRAME, str(out)], check=True, cwd=REPO_ROOT,
                       env={**os.environ, "LP_NUM_THREADS": count, "MUJOCO_GL": "egl"})
        frames[count] = np.load(out)
    assert (frames["0"]["depth"] > 0).mean() > 0.5
    for name in ("rgb", "depth"):
        np.testing.assert_array_equal(frames["0"][name], frames["2"][name])
