"""The five deformation families of the bag handles: VC, HC, DC, TF, IF.

Each family is a parametric distribution over the initial (rest) shape of both handles,
sampled with a seeded generator. A handle is an arch between its outer and inner pin
(see :mod:`dexknot.sim.keypoints`) built from a planar loop profile, placed in 3-D by
an "up" direction that can vary along the handle:

- ``tilt`` (deg): rotation of the arch about its pin axis, 0 = standing vertically,
  90 = lying flat towards the camera (-x); negative tilts away from the camera.
- ``lean`` (deg): shear of the arch along the pin axis (bag y), apex displaced sideways;
  positive = towards the bag's centre for each handle ("inward").
- ``twist`` (deg): change of the tilt from the outer to the inner pin, which makes the
  handle non-planar (a twisted strip).
- ``bulge`` (rad): how much wider than the rim gap the loop is (0 = half ellipse).
- ``section``: ``rope`` (circle section, compressed handle) or ``ribbon`` (box section,
  splayed flat).

Families (ranges are params, ``synth.deformation.<label>``):
VC vertical-compressed: ropes standing up; HC horizontal-compressed: ropes lying down;
DC diagonal-compressed: ropes tilted between VC and HC; TF twisted-flat: ribbons tilted
back so their broad face looks at the head camera, leaning inward and twisted; IF
inclined-flat: ribbons tilted back and leaning to one side, both handles the same side.
A box-section rod's width lies in the plane of its arch, so a ribbon looks flat to the
camera when its arch plane faces the camera (tilted away from it, or lying down) and
thin when tilted ~45 deg towards it (edge-on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dexknot.config import SynthDeformationParams, SynthFamilyParams
from dexknot.sim.catalog import BagSpec

SECTIONS = ("rope", "ribbon")


@dataclass(frozen=True)
class HandleShape:
    """Sampled shape parameters of one handle; angles in degrees, bulge in radians."""

    tilt: float
    lean: float
    twist: float
    bulge: float


@dataclass(frozen=True)
class DeformationSample:
    """A sampled deformation state: the section and each handle's shape."""

    label: str
    section: str
    left: HandleShape
    right: HandleShape


def family(params: SynthDeformationParams, label: str) -> SynthFamilyParams:
    """The parameter ranges of one family."""
    return getattr(params, label)


def _uniform(rng: np.random.Generator, bounds: list[float]) -> float:
    lo, hi = float(bounds[0]), float(bounds[1])
    return float(rng.uniform(lo, hi)) if hi > lo else lo


def sample_deformation(params: SynthDeformationParams, label: str, rng: np.random.Generator) -> DeformationSample:
    """Draw one state of family ``label``.

    The two handles share the family's tilt and lean up to ``pair_jitter`` (deg), so a
    state is coherent (both handles lean the same way in IF, mirror-symmetric in TF).
    ``lean_same_side``: the lean sign is drawn once per sample and applied in world y
    (IF); otherwise lean is inward for both handles.
    """
    fam = family(params, label)
    tilt = _uniform(rng, fam.tilt_deg)
    lean = _uniform(rng, fam.lean_deg)
    twist = _uniform(rng, fam.twist_deg)
    side = 1.0 if rng.random() < 0.5 else -1.0
    shapes = []
    for handle in ("left", "right"):
        jit = rng.uniform(-fam.pair_jitter_deg, fam.pair_jitter_deg, size=3)
        handle_lean = lean + jit[1]
        if fam.lean_same_side:
            # World-frame lean: +side means towards +y; inward for the left handle is -y.
            handle_lean = handle_lean * side * (-1.0 if handle == "left" else 1.0)
        shapes.append(HandleShape(tilt=tilt + jit[0], lean=handle_lean, twist=twist + jit[2],
                                  bulge=_uniform(rng, fam.bulge_rad)))
    return DeformationSample(label=label, section=fam.section, left=shapes[0], right=shapes[1])


def _profile(bulge: float, gap: float, height: float, s: np.ndarray) -> np.ndarray:
    """Planar loop profile: (N, 2) points (along pin axis from outer pin, up), through both pins."""
    phi = (np.pi + bulge) - s * (np.pi + 2.0 * bulge)
    semi_a = (gap / 2.0) / np.cos(bulge)
    a = gap / 2.0 + semi_a * np.cos(phi)
    b = height * (np.sin(phi) + np.sin(bulge))
    return np.stack([a, b], axis=1)


def handle_curve(outer: np.ndarray, inner: np.ndarray, length: float, shape: HandleShape, n_vertices: int,
                 inward: np.ndarray, camera_side: np.ndarray, up: np.ndarray) -> np.ndarray:
    """3-D rest curve of one handle with the requested arc length.

    Args:
        outer, inner: (3,) pin positions (m), same frame as the direction vectors.
        length: handle arc length (m).
        shape: tilt, lean, twist, bulge.
        n_vertices: number of vertices (segments + 1).
        inward: (3,) unit vector from the outer pin towards the bag centre.
        camera_side: (3,) unit vector of tilt 90 deg (towards the camera, horizontal).
        up: (3,) unit vertical.
    Returns:
        (n_vertices, 3) points, vertex 0 at ``outer``, last at ``inner``, equal edge lengths.
    """
    gap = float(np.linalg.norm(inner - outer))
    axis = (inner - outer) / gap
    s_dense = np.linspace(0.0, 1.0, 16 * n_vertices)
    tilt = np.radians(shape.tilt + shape.twist * (s_dense - 0.5))
    lean = np.radians(shape.lean)

    def build(height: float) -> np.ndarray:
        prof = _profile(shape.bulge, gap, height, s_dense)
        upvec = (np.cos(tilt)[:, None] * up[None] + np.sin(tilt)[:, None] * camera_side[None])
        direction = np.cos(lean) * upvec + np.sin(lean) * inward[None]
        return outer[None] + prof[:, :1] * axis[None] + prof[:, 1:] * direction

    def arc(points: np.ndarray) -> float:
        return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())

    lo, hi = 0.0, length
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if arc(build(mid)) < length:
            lo = mid
        else:
            hi = mid
    dense = build(0.5 * (lo + hi))
    # Resample at equal arc length so every edge has the same rest length.
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    targets = np.linspace(0.0, cum[-1], n_vertices)
    return np.stack([np.interp(targets, cum, dense[:, k]) for k in range(3)], axis=1)


def handle_curves(bag: BagSpec, sample: DeformationSample, n_segments: int, rim_clearance: float
                  ) -> dict[str, np.ndarray]:
    """Rest curves of both handles in the bag frame (m), vertex 0 at the outer pin.

    Args:
        rim_clearance: height of the pins above the rim (m), so the handle does not start inside the body.
    """
    pins = bag.pin_positions()
    up = np.array([0.0, 0.0, 1.0])
    camera_side = np.array([-1.0, 0.0, 0.0])
    out = {}
    for name, shape in (("left", sample.left), ("right", sample.right)):
        y_outer, y_inner = pins[name]
        outer = np.array([0.0, y_outer, bag.rim_height(y_outer) + rim_clearance])
        inner = np.array([0.0, y_inner, bag.rim_height(y_inner) + rim_clearance])
        inward = np.array([0.0, -np.sign(y_outer), 0.0])
        out[name] = handle_curve(outer, inner, bag.handle.length, shape, n_segments + 1, inward, camera_side, up)
    return out
