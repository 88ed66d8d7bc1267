import numpy as np
import pytest

from dexknot.config import SynthParams
from dexknot.sim.deformation import handle_curves, sample_deformation


def _arch_stats(curve: np.ndarray, y_sign: float) -> tuple[float, float, float]:
    """Tilt (deg, towards camera -x), inward lean (deg) and planarity residual (m) of one rest curve."""
    base = 0.5 * (curve[0] + curve[-1])
    apex = curve[len(curve) // 2] - base
    tilt = np.degrees(np.arctan2(-apex[0], apex[2]))
    lean = np.degrees(np.arctan2(-y_sign * apex[1], np.hypot(apex[0], apex[2])))
    centred = curve - curve.mean(axis=0)
    planarity = np.linalg.svd(centred, compute_uv=False)[2] / np.sqrt(len(curve))
    return tilt, lean, planarity


def _family_stats(catalog, label, n=12):
    params = SynthParams()
    rng = np.random.default_rng(3)
    out = []
    for i in range(n):
        bag = catalog.bags[f"bag0{1 + i % 6}"]
        sample = sample_deformation(params.deformation, label, rng)
        curves = handle_curves(bag, sample, 24, 0.006)
        left = _arch_stats(curves["left"], +1.0)
        right = _arch_stats(curves["right"], -1.0)
        world_lean = (-left[1], right[1])  # towards +y positive
        out.append((sample.section, left, right, world_lean))
    return out


def test_curves_have_catalog_length_and_pins(catalog):
    bag = catalog.bags["bag02"]
    sample = sample_deformation(SynthParams().deformation, "TF", np.random.default_rng(0))
    curves = handle_curves(bag, sample, 24, 0.006)
    for name, curve in curves.items():
        length = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum()
        assert length == pytest.approx(bag.handle.length, rel=0.01)
        edges = np.linalg.norm(np.diff(curve, axis=0), axis=1)
        assert edges.std() / edges.mean() < 0.01
        outer, inner = bag.pin_positions()[name]
        assert curve[0, 1] == pytest.approx(outer) and curve[-1, 1] == pytest.approx(inner)


def test_family_statistics_differ_as_intended(catalog):
    stats = {label: _family_stats(catalog, label) for label in ("VC", "HC", "DC", "TF", "IF")}
    tilt = {k: np.mean([s[1][0] for s in v] + [s[2][0] for s in v]) for k, v in stats.items()}
    # DC lies between VC (upright) and HC (lying down).
    assert tilt["VC"] < tilt["DC"] < tilt["HC"]
    assert abs(tilt["VC"]) < 15 and tilt["HC"] > 60
    # Flat states are ribbons, compressed ones ropes.
    assert {s[0] for s in stats["TF"] + stats["IF"]} == {"ribbon"}
    assert {s[0] for s in stats["VC"] + stats["HC"] + stats["DC"]} == {"rope"}
    # IF: both handles lean clearly to the same side.
    for _, _, _, (lean_l, lean_r) in stats["IF"]:
        assert np.sign(lean_l) == np.sign(lean_r) and min(abs(lean_l), abs(lean_r)) > 20
    # TF: both lean inward (mirror) and are twisted (non-planar), unlike VC.
    for _, left, right, _ in stats["TF"]:
        assert left[1] > 0 and right[1] > 0
    planar_tf = np.mean([s[1][2] for s in stats["TF"]])
    planar_vc = np.mean([s[1][2] for s in stats["VC"]])
    assert planar_tf > 3 * planar_vc
