import numpy as np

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
