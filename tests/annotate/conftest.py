"""A small RGB-D scene for the annotation tests: a raised textured 'bag' on a flat table, seen
from straight above, with ground truth, plus an untrained real encoder folder."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from dexknot.annotate.proposals import reference_from_frame
from dexknot.annotate.recordings import RecordingSet, read_first_frame
from dexknot.annotate.server import AnnotationServer, AnnotationSession
from dexknot.config import TrackParams
from dexknot.config.perception import CloudParams, KeypointParams
from dexknot.core.camera import Intrinsics
from dexknot.correspondence.bundle import TrainingCloud, save_bundle
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
from dexknot.io.recording import Annotations, RecordingMeta, write_folder_recording

WIDTH, HEIGHT = 160, 120
BAG_ROWS, BAG_COLS = (30, 90), (40, 120)
HOLE = (slice(5, 15), slice(5, 15))  # a patch without depth (top-left corner, on the table)
KEYPOINTS = np.stack([np.linspace(48, 112, 10), np.where(np.arange(10) % 2 == 0, 45.0, 75.0)], axis=1)
FULL_BOX = (0.0, 0.0, WIDTH - 1.0, HEIGHT - 1.0)


def scene_recording(path: Path, annotated: bool = True, n_frames: int = 2) -> Path:
    """A folder recording: table at 1.0 m, the bag's top 0.2 m above it; 10 keypoints on the bag."""
    rng = np.random.default_rng(0)
    rgb = np.full((n_frames, HEIGHT, WIDTH, 3), (150, 120, 90), np.uint8)
    rgb[:, slice(*BAG_ROWS), slice(*BAG_COLS)] = rng.integers(0, 80, (BAG_ROWS[1] - BAG_ROWS[0],
                                                                     BAG_COLS[1] - BAG_COLS[0], 3))
    depth = np.full((n_frames, HEIGHT, WIDTH), 1000, np.uint16)
    depth[:, slice(*BAG_ROWS), slice(*BAG_COLS)] = 800
    depth[(slice(None), *HOLE)] = 0
    camera_to_base = np.eye(4)
    camera_to_base[:3, :3] = np.diag([1.0, -1.0, -1.0])
    camera_to_base[2, 3] = 1.0
    meta = RecordingMeta(bag_id="bag01", deformation="VC", fps=10.0,
                         intrinsics=Intrinsics(fx=100.0, fy=100.0, cx=WIDTH / 2, cy=HEIGHT / 2, width=WIDTH,
                                               height=HEIGHT),
                         depth_scale=0.001, camera_to_base=camera_to_base, source="test")
    truth = {"keypoints_2d": np.repeat(KEYPOINTS[None], n_frames, 0).astype(np.float32)}
    write_folder_recording(path, meta, rgb, depth, Annotations(keypoints_xy=KEYPOINTS, box=FULL_BOX), truth)
    if not annotated:
        (path / "annotations.json").unlink()
    return path


def small_track_params() -> TrackParams:
    """The scene's workspace (base frame: table at z = 0), a small cloud (points about 2 px = 16 mm apart)."""
    return TrackParams(cloud=CloudParams(n_points=512, workspace_min=[-2.0, -2.0, 0.05],
                                         workspace_max=[2.0, 2.0, 0.5], max_points_before_filter=4096,
                                         min_points=64),
                       keypoints=KeypointParams(max_attach_distance_m=0.03))


@pytest.fixture
def recordings_dir(tmp_path: Path) -> Path:
    root = tmp_path / "recordings"
    scene_recording(root / "bag01_VC_000", annotated=False)
    scene_recording(root / "bag01_VC_001", annotated=True)
    return root


@pytest.fixture
def encoder_dir(tmp_path: Path) -> Path:
    """An untrained real PointNet++ encoder and a reference from the annotated scene."""
    torch.manual_seed(0)
    encoder = PointNet2Encoder(PointNet2Config(feature_dim=16, sa_npoints=(64, 16), sa_radii=(0.2, 0.4),
                                               sa_nsamples=(8, 8), sa_mlps=((16,), (32,)), fp_mlps=((16,), (32,)),
                                               head_hidden=16)).eval()
    frame = read_first_frame(scene_recording(tmp_path / "reference" / "bag01_VC_000"))
    reference = reference_from_frame(encoder, frame, small_track_params(), seed=0)
    return save_bundle(tmp_path / "encoder", encoder, reference, {"trained": False},
                       training_cloud=TrainingCloud(small_track_params().cloud, len(reference.cloud)))


@pytest.fixture
def serve() -> Iterator:
    """Start an :class:`AnnotationServer` in a thread; stopped after the test."""
    servers: list[AnnotationServer] = []

    def start(recordings_dir: Path, proposer=None) -> AnnotationServer:
        session = AnnotationSession(RecordingSet(recordings_dir), proposer, KeypointParams(), 5.0)
        server = AnnotationServer(session)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return server

    yield start
    for server in servers:
        server.shutdown()
        server.server_close()
