import dataclasses

import cv2
import numpy as np
import pytest

from dexknot.config import SynthDepthNoiseParams
from dexknot.sim.depth_noise import apply_depth_noise, to_depth_units


def test_noise_grows_with_depth_and_keeps_no_return():
    depth = np.zeros((200, 200), np.float32)
    depth[:, :100] = 0.6
    depth[:, 100:190] = 1.8
    params = SynthDepthNoiseParams(missing_rate=0.0, edge_dropout=0.0)
    out = apply_depth_noise(depth, 615.0, params, np.random.default_rng(0))
    near = out[:, 10:90][out[:, 10:90] > 0]
    far = out[:, 110:180][out[:, 110:180] > 0]
    assert far.std() > 4 * near.std()
    assert np.all(out[:, 190:] == 0)
    again = apply_depth_noise(depth, 615.0, params, np.random.default_rng(0))
    np.testing.assert_array_equal(out, again)


def test_edges_drop_out():
    depth = np.full((100, 100), 0.8, np.float32)
    depth[:, 50:] = 1.2
    params = SynthDepthNoiseParams(missing_rate=0.0, edge_dropout=1.0, edge_width_px=2)
    out = apply_depth_noise(depth, 615.0, params, np.random.default_rng(1))
    assert np.all(out[:, 48:52] == 0) and np.all(out[:, :45] > 0)


def test_units():
    units = to_depth_units(np.array([0.0, 0.5004, 80.0]), 0.001)
    np.testing.assert_array_equal(units, [0, 500, 0])


def _noise_by_formula(depth, focal_px, params, rng):
    """The depth imperfections written out with a temporary per operation (the in-place version must equal it)."""
    valid = depth > 0
    fb = np.float32(focal_px * params.baseline)
    disparity = fb / np.where(valid, depth, np.float32(1.0))
    disparity += np.float32(params.disparity_noise_px) * rng.standard_normal(depth.shape, dtype=np.float32)
    if params.subpixel_step_px > 0:
        step = np.float32(params.subpixel_step_px)
        disparity = np.round(disparity / step) * step
    ok = valid & (disparity > 0)
    out = np.zeros_like(depth)
    np.divide(fb, disparity, out=out, where=ok)
    jump = np.zeros(depth.shape, dtype=np.uint8)
    dz_x = np.abs(np.diff(depth, axis=1)) > params.edge_threshold
    dz_y = np.abs(np.diff(depth, axis=0)) > params.edge_threshold
    jump[:, 1:] |= dz_x
    jump[:, :-1] |= dz_x
    jump[1:, :] |= dz_y
    jump[:-1, :] |= dz_y
    if params.edge_width_px > 1:
        size = 2 * (params.edge_width_px - 1) + 1
        jump = cv2.dilate(jump, np.ones((size, size), np.uint8))
    uniform = rng.random(depth.shape, dtype=np.float32)
    drop = np.where(jump > 0, uniform < params.edge_dropout, uniform < params.missing_rate)
    out[drop] = 0.0
    out[(out < params.min_range) | (out > params.max_range)] = 0.0
    return out


@pytest.mark.parametrize("changes", [{}, {"edge_width_px": 1}, {"edge_width_px": 3}, {"subpixel_step_px": 0.0},
                                     {"min_range": 0.7, "max_range": 1.3}])
def test_noise_equals_its_formula_bitwise(changes):
    rng = np.random.default_rng(4)
    ramp = np.linspace(0.5, 1.5, 160)[None, :] + np.zeros((120, 1))
    depth = (ramp * (rng.random((120, 160)) > 0.01)).astype(np.float32)  # holes: no return
    depth[:, 80:] += np.float32(0.3)  # a depth edge
    params = dataclasses.replace(SynthDepthNoiseParams(), **changes)
    got = apply_depth_noise(depth, 615.0, params, np.random.default_rng(9))
    expected = _noise_by_formula(depth, 615.0, params, np.random.default_rng(9))
    assert got.dtype == np.float32 and 0 < (got == 0).mean() < 1 and (got != depth).any()
    np.testing.assert_array_equal(got, expected)
