"""The head camera's one-pass frames (no labels) equal the two-pass frames bitwise."""

from __future__ import annotations

import numpy as np

from dexknot.sim.camera import LABEL_BAG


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
