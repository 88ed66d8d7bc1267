"""Look at a demonstration episode in 3-D: log it to Rerun (``dexknot view EPISODE``).

What is logged, for a demonstration HDF5 (:mod:`dexknot.io.demo_episode`):

* ``world/camera``: the head camera's pose (``camera_to_base``, robot base frame, metres) and
  pinhole (the episode's intrinsics), with ``rgb`` (H, W, 3 uint8) and ``depth`` (H, W uint16,
  ``meter`` = 1 / depth_scale units per metre) images under it, per step;
* ``world/bag_cloud``: the bag cloud of each step as the perception builds it
  (:func:`dexknot.perception.geometry.build_cloud` with the params' ``cloud``), coloured from RGB;
* ``world/keypoints/true``: the 10 true keypoints (synthetic episodes only), labelled K1..K10;
* ``joints/state/<joint>`` and ``joints/action/<joint>``: the 26 joint positions and commands
  (radians) as time series;
* ``episode``: bag, deformation, success, source, fps as a text document.

Timelines: ``step`` (sequence) and ``time`` (seconds from the episode start).

Not logged because the files do not hold them: perceived keypoints and their validity (the
``demos`` stage keeps them only in its replay store), knot-check stages (the evaluation
writes per-trial outcomes to ``evaluate.report``, not per-step files), and runtime sessions
(the runtime writes no session recording).

Rerun (``rerun-sdk``, the ``view`` extra), h5py and open3d are imported only when an episode is viewed. Without a viewer the
recording goes to an ``.rrd`` file (``rerun FILE.rrd`` opens it later), so this works on a
headless machine.
"""

from __future__ import annotations

import logging
import os
import socket
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dexknot.core.errors import DexKnotError
from dexknot.core.joints import JOINT_NAMES

if TYPE_CHECKING:
    from dexknot.config.perception import CloudParams
    from dexknot.io.demo_episode import DemoEpisode

log = logging.getLogger(__name__)

APPLICATION_ID = "dexknot"
# The Rerun viewer's default gRPC port (`rerun` listens on it when started without arguments).
VIEWER_PORT = 9876
VIEWER_PROBE_TIMEOUT_S = 0.2
KEYPOINT_RADIUS_M = 0.012
CLOUD_RADIUS_M = 0.003
EPISODE_SUFFIXES = (".h5", ".hdf5")


class EpisodeViewError(DexKnotError, ValueError):
    """The file cannot be shown (not an episode format ``dexknot view`` reads, or Rerun is missing)."""


def default_rrd_path(episode_path: str | Path, reports_dir: str | Path = "reports/view") -> Path:
    """``reports/view/<episode stem>.rrd``: not beside the episode, whose folder DVC may track."""
    return Path(reports_dir) / f"{Path(episode_path).stem}.rrd"


def viewer_running(host: str = "127.0.0.1", port: int | None = None) -> bool:
    """Whether something listens on the Rerun viewer's port (default :data:`VIEWER_PORT`): a viewer to stream to."""
    try:
        with socket.create_connection((host, VIEWER_PORT if port is None else port), timeout=VIEWER_PROBE_TIMEOUT_S):
            return True
    except OSError:
        return False


def _rerun() -> Any:
    try:
        import rerun
    except ImportError as exc:
        raise EpisodeViewError("dexknot view needs rerun-sdk: pip install -e '.[view]' "
                               f"(rerun-sdk==0.41.0) ({exc})") from None
    return rerun


def _log_episode(rec: Any, rr: Any, episode: DemoEpisode, cloud_params: CloudParams, seed: int) -> None:
    # open3d (~2 s) comes with the cloud code: only `dexknot view` pays for it, not every CLI command.
    from dexknot.perception.geometry import build_cloud

    meta = episode.meta
    intr = meta.intrinsics
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/camera", rr.Transform3D(translation=meta.camera_to_base[:3, 3],
                                           mat3x3=meta.camera_to_base[:3, :3]), static=True)
    rec.log("world/camera", rr.Pinhole(focal_length=[intr.fx, intr.fy], principal_point=[intr.cx, intr.cy],
                                       width=intr.width, height=intr.height,
                                       camera_xyz=rr.ViewCoordinates.RDF), static=True)
    rec.log("episode", rr.TextDocument(
        f"bag {meta.bag_id}, deformation {meta.deformation}, success {meta.success}, source {meta.source}, "
        f"{episode.n_steps} steps at {meta.fps:g} fps"), static=True)
    steps = np.arange(episode.n_steps)
    times = episode.timestamps.astype(np.float64)
    indexes = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=times)]
    for j, name in enumerate(JOINT_NAMES):
        rec.send_columns(f"joints/state/{name}", indexes=indexes,
                         columns=rr.Scalars.columns(scalars=episode.qpos[:, j]))
        rec.send_columns(f"joints/action/{name}", indexes=indexes,
                         columns=rr.Scalars.columns(scalars=episode.action[:, j]))
    labels = [f"K{k + 1}" for k in range(10)]
    rng = np.random.default_rng(seed)
    for step in range(episode.n_steps):
        rec.set_time("step", sequence=step)
        rec.set_time("time", duration=float(times[step]))
        rgb = episode.head_rgb[step]
        depth = episode.head_depth[step]
        rec.log("world/camera/rgb", rr.Image(rgb))
        rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0 / meta.depth_scale))
        cloud = build_cloud(depth, None, intr, meta.depth_scale, meta.camera_to_base, cloud_params, rng)
        if cloud.n_unique:
            colors = rgb.reshape(-1, 3)[np.clip(cloud.pixel_index, 0, None)]
            rec.log("world/bag_cloud", rr.Points3D(cloud.points, colors=colors, radii=CLOUD_RADIUS_M))
        else:
            rec.log("world/bag_cloud", rr.Clear(recursive=False))
        if episode.keypoints_3d_gt is not None:
            rec.log("world/keypoints/true", rr.Points3D(episode.keypoints_3d_gt[step], labels=labels,
                                                        radii=KEYPOINT_RADIUS_M, colors=[40, 200, 80]))


def view_episode(path: str | Path, cloud_params: CloudParams, out: str | Path | None = None,
                 connect: str | None = None, seed: int = 0) -> Path | None:
    """Log the episode at ``path`` to Rerun; returns the ``.rrd`` written, or None when streamed.

    Args:
        path: a demonstration HDF5 file (``.h5``/``.hdf5``).
        cloud_params: the perception's cloud knobs (params.yaml ``cloud``).
        out: the ``.rrd`` file to write (atomically). None: stream to ``connect`` or to a
            viewer running on this machine's default port, else write :func:`default_rrd_path`.
        connect: a viewer's gRPC URL (``rerun+http://HOST:9876/proxy``) to stream to.
        seed: seeds the cloud's with-replacement fill (a few points) so a file views the same.

    Raises:
        EpisodeViewError: not a file ``dexknot view`` reads, or rerun-sdk is missing.
        DemoEpisodeError: the HDF5 file does not match the demonstration format.
    """
    from dexknot.io.demo_episode import read_demo_episode

    path = Path(path)
    if not path.is_file():
        raise EpisodeViewError(f"{path}: no such file")
    if path.suffix.lower() not in EPISODE_SUFFIXES:
        raise EpisodeViewError(f"{path}: expected a demonstration episode ({', '.join(EPISODE_SUFFIXES)}); "
                               "evaluation trials and runtime sessions write no per-step recording to view")
    episode = read_demo_episode(path, limit_tolerance=np.inf)
    rr = _rerun()
    rec = rr.RecordingStream(APPLICATION_ID)
    if out is None and (connect is not None or viewer_running()):
        rec.connect_grpc(connect) if connect else rec.connect_grpc()
        _log_episode(rec, rr, episode, cloud_params, seed)
        rec.flush()
        log.info("streamed %s to the Rerun viewer%s", path, f" at {connect}" if connect else "")
        return None
    target = Path(out) if out is not None else default_rrd_path(path)
    if target.suffix != ".rrd":
        raise EpisodeViewError(f"--out {target}: expected a .rrd file")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        rec.save(tmp)
        _log_episode(rec, rr, episode, cloud_params, seed)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    log.info("wrote %s (%d steps); open it with: rerun %s", target, episode.n_steps, target)
    return target
