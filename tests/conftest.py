"""Shared fixtures: small, real recordings written through the project's own writer."""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")

import numpy as np
import pytest

from dexknot.core.camera import Intrinsics
from dexknot.io.recording import Annotations, RecordingMeta, write_folder_recording

REPO_ROOT = Path(__file__).resolve().parents[1]
CATALOG = REPO_ROOT / "configs" / "bags.yaml"
# Debian's chromium for the Playwright browser tests (the annotation page, the MLflow UI): Playwright never
# downloads a browser here; the `chromium` fixture installs the Debian package when missing (as root) or skips.
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update",
                 "--disable-default-apps", "--disable-sync", "--no-first-run", "--disable-gpu"]


@pytest.fixture(scope="module")
def chromium() -> Path:
    if not CHROMIUM.exists():
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            pytest.skip("Debian chromium is missing and cannot be installed here (needs root and apt-get)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        result = subprocess.run(["apt-get", "install", "-y", "--no-install-recommends", "chromium"], env=env,
                                capture_output=True, text=True)
        if result.returncode != 0 or not CHROMIUM.exists():
            pytest.skip(f"apt-get install chromium failed: {result.stderr.strip()[-300:]}")
    return CHROMIUM


def make_recording(path: Path, n_frames: int = 4, width: int = 64, height: int = 48, seed: int = 0,
                   deformation: str = "VC", with_ground_truth: bool = True) -> Path:
    """A tiny textured RGB-D recording with 10 annotated keypoints."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(n_frames, height, width, 3), dtype=np.uint8)
    depth = rng.integers(400, 1500, size=(n_frames, height, width), dtype=np.uint16)
    keypoints = np.stack([np.linspace(5, width - 5, 10), np.full(10, height / 2)], axis=1)
    meta = RecordingMeta(bag_id="bag01", deformation=deformation, fps=10.0,
                         intrinsics=Intrinsics(fx=60.0, fy=60.0, cx=width / 2, cy=height / 2, width=width,
                                               height=height),
                         depth_scale=0.001, camera_to_base=np.eye(4), source="test")
    truth = {"keypoints_2d": np.repeat(keypoints[None], n_frames, 0).astype(np.float32),
             "visible": np.ones((n_frames, 10), bool)} if with_ground_truth else None
    return write_folder_recording(path, meta, rgb, depth, Annotations(keypoints_xy=keypoints), truth)


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    return make_recording(tmp_path / "recordings" / "bag01_VC_000")


@pytest.fixture(scope="session")
def catalog():
    """The shipped bag catalog (the simulated world's bags)."""
    from dexknot.sim.catalog import load_catalog

    return load_catalog(CATALOG)


@dataclass
class RobotOverBag:
    """A settled robot world (bag01, VC) with the right hand swung over the bag, and its head camera.

    The hand occludes part of the bag: depth images of it have occlusion edges between robot, bag and table.
    """

    synth: object  # SynthParams of the shipped catalog
    world: object  # dexknot.sim.robot_world.RobotWorld, forwarded at the posture
    camera: object  # dexknot.sim.camera.HeadCamera "head" (closed after the test)


@pytest.fixture
def robot_over_bag(catalog):
    """The robot-over-bag scene shared by the camera and self-filter tests (imports sim lazily: mujoco)."""
    import mujoco

    import dexknot.sim  # noqa: F401  (selects MUJOCO_GL=egl before mujoco renders)
    from dexknot.config import KnotParams, RobotParams, SynthParams
    from dexknot.core.joints import joint_slice
    from dexknot.robot.model import home_posture
    from dexknot.sim.camera import HeadCamera
    from dexknot.sim.robot_world import build_robot_world

    synth = SynthParams(catalog=str(CATALOG))
    world = build_robot_world(catalog.bags["bag01"], "VC", synth, RobotParams(), KnotParams(), np.random.default_rng(5))
    state = home_posture(RobotParams())
    # The shoulder pitch brings the right hand over the bag.
    state[joint_slice("right", "arm").start + 1] += 0.5
    world.robot.set_qpos(world.data, state)
    mujoco.mj_forward(world.model, world.data)
    camera = HeadCamera(world.model, "head", synth.world.zfar)
    try:
        yield RobotOverBag(synth, world, camera)
    finally:
        camera.close()
