"""`dexknot doctor`: check that this machine can run the pipeline, with a hint for each failure."""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import platform
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

PACKAGES = ("numpy", "torch", "pytorch-lightning", "mujoco", "open3d", "opencv-python-headless", "dvc", "mlflow",
            "omegaconf", "zarr", "pyrealsense2", "diffusers")
MIN_FREE_DISK_GB = 5.0
CHECK_TIMEOUT_S = 120

_EGL_PROBE = """
import os
os.environ["MUJOCO_GL"] = "egl"
import mujoco
model = mujoco.MjModel.from_xml_string(
    '<mujoco><visual><quality shadowsize="0" offsamples="0"/></visual>'
    '<worldbody><light pos="0 0 1"/><geom type="sphere" size="0.1" rgba="1 0 0 1"/>'
    '<camera name="c" pos="0 0 1"/></worldbody></mujoco>')
data = mujoco.MjData(model)
mujoco.mj_forward(model, data)
with mujoco.Renderer(model, 48, 64) as renderer:
    renderer.update_scene(data, camera="c")
    image = renderer.render()
red, green = int(image[24, 32, 0]), int(image[24, 32, 1])
assert red > 100 and red > green + 50, image[24, 32]
"""


@dataclass
class Check:
    name: str
    ok: bool
    detail: str


def _versions() -> Check:
    found, missing = [], []
    for name in PACKAGES:
        try:
            found.append(f"{name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            missing.append(name)
    detail = f"python {platform.python_version()}; " + ", ".join(found)
    if missing:
        return Check("packages", False, f"missing {missing}: run `make install`. Found: {detail}")
    return Check("packages", True, detail)


def _egl() -> Check:
    result = subprocess.run([sys.executable, "-c", _EGL_PROBE], capture_output=True, text=True,
                            timeout=CHECK_TIMEOUT_S)
    if result.returncode != 0:
        tail = (result.stderr.strip().splitlines() or ["?"])[-1]
        return Check("mujoco EGL rendering", False,
                     f"{tail}. Needs the Debian packages libegl1 and libgl1 (scripts/install_system_packages.sh)")
    return Check("mujoco EGL rendering", True, "rendered a 64x48 frame offscreen")


def _open3d() -> Check:
    import numpy as np
    import open3d as o3d

    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-1, 1, (500, 2)), np.zeros(500)]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    plane, inliers = cloud.segment_plane(distance_threshold=0.01, ransac_n=3, num_iterations=50)
    if len(inliers) < 450:
        return Check("open3d", False, f"plane fit found only {len(inliers)} of 500 inliers")
    return Check("open3d", True, f"open3d {o3d.__version__}: plane segmentation works")


def _mlflow_store() -> Check:
    from dexknot.experiment_tracking import (DEFAULT_EXPERIMENT, disable_usage_reports, resolve_tracking_uri,
                                             training_view_url)

    disable_usage_reports()
    from mlflow import MlflowClient

    uri = resolve_tracking_uri()
    try:
        experiments = MlflowClient(tracking_uri=uri).search_experiments()
    except Exception as exc:  # any backend failure is what the user needs to see
        return Check("mlflow store", False, f"{uri}: {exc}")
    # The project's experiment first (params mlflow.experiment defaults to it), else any but MLflow's "Default".
    tracked = sorted((e for e in experiments if e.name != "Default"), key=lambda e: e.name != DEFAULT_EXPERIMENT)
    view = f", then open {training_view_url('http://127.0.0.1:5000', tracked[0].experiment_id)}" if tracked else ""
    return Check("mlflow store", True, f"{uri} ({len(experiments)} experiments); "
                                       f"UI: mlflow ui --backend-store-uri {uri}{view}")


def _repository() -> Check:
    root = Path.cwd()
    if shutil.which("git") is None:
        return Check("git + dvc repository", False, "git not found: install the Debian package git")
    inside = subprocess.run(["git", "rev-parse", "--is-inside-work-tree"], capture_output=True, text=True, cwd=root)
    if inside.returncode != 0:
        return Check("git + dvc repository", False, f"{root} is not a git checkout: DVC needs one")
    if not (root / ".dvc").is_dir():
        return Check("git + dvc repository", False, f"{root} has no .dvc/: run doctor from the repo root")
    return Check("git + dvc repository", True, str(root))


def _disk() -> Check:
    free_gb = shutil.disk_usage(Path.cwd()).free / 2**30
    ok = free_gb >= MIN_FREE_DISK_GB
    return Check("free disk", ok, f"{free_gb:.1f} GiB free" + ("" if ok else f" (want >= {MIN_FREE_DISK_GB} GiB)"))


CHECKS: tuple[Callable[[], Check], ...] = (_versions, _egl, _open3d, _mlflow_store, _repository, _disk)


def run_doctor() -> list[Check]:
    """Run every check; a check that raises is reported as failed with its error."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    results = []
    for check in CHECKS:
        try:
            results.append(check())
        except Exception as exc:  # a broken install must be reported, not crash the doctor
            results.append(Check(check.__name__.strip("_"), False, f"{type(exc).__name__}: {exc}"))
    return results
