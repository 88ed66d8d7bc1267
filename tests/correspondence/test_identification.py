"""Reference observation files, learned and geometric identification, projection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dexknot.correspondence.dataset import synthetic_sheet
from dexknot.correspondence.identification import (
    KeypointReferenceError,
    ReferenceObservation,
    encode_cloud,
    identify_keypoints,
    identify_keypoints_geometric,
    principal_frame,
    project_keypoints,
)
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder

TINY = PointNet2Config(feature_dim=16, sa_npoints=(64, 16), sa_radii=(0.2, 0.4), sa_nsamples=(16, 16),
                       sa_mlps=((16, 16), (32, 32)), fp_mlps=((32,), (32,)), head_hidden=32)


def rotation(yaw: float, pitch: float = 0.0) -> np.ndarray:
    cz, sz, cy, sy = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return rz @ ry


@pytest.fixture
def encoder() -> PointNet2Encoder:
    torch.manual_seed(0)
    return PointNet2Encoder(TINY).eval()


@pytest.fixture
def reference_cloud() -> tuple[np.ndarray, np.ndarray]:
    return synthetic_sheet(300, bend=0.1, twist=0.8, rng=np.random.default_rng(0))


def test_reference_round_trip_and_validation(tmp_path, encoder, reference_cloud):
    cloud, kp = reference_cloud
    ref = ReferenceObservation.from_encoder(encoder, cloud, kp, keep_all_features=True)
    assert ref.keypoint_features.shape == (10, 16) and ref.features.shape == (300, 16)
    np.testing.assert_allclose(np.linalg.norm(ref.keypoint_features, axis=1), 1.0, rtol=1e-5)
    loaded = ReferenceObservation.load(ref.save(tmp_path / "reference.npz"))
    for name in ("cloud", "keypoint_idx", "keypoint_features", "features"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(ref, name))
    small = ReferenceObservation.from_encoder(encoder, cloud, kp)
    assert small.features is None
    assert ReferenceObservation.load(small.save(tmp_path / "small.npz")).features is None
    with pytest.raises(KeypointReferenceError, match="keypoint_features"):
        ReferenceObservation(cloud, kp, ref.keypoint_features[:5])
    with pytest.raises(KeypointReferenceError, match="keypoint_idx"):
        ReferenceObservation(cloud, kp + 300, ref.keypoint_features)
    np.savez(tmp_path / "other.npz", cloud=cloud)
    with pytest.raises(KeypointReferenceError, match=r"other.npz: field 'format'"):
        ReferenceObservation.load(tmp_path / "other.npz")
    (tmp_path / "broken.npz").write_bytes(b"xx")
    with pytest.raises(KeypointReferenceError, match="broken.npz"):
        ReferenceObservation.load(tmp_path / "broken.npz")


def test_learned_identification_recovers_keypoints_on_a_moved_shuffled_copy(encoder, reference_cloud):
    # Any encoder does this exactly: clouds are centred and scaled before the network and it is
    # permutation-equivariant, so a translated, scaled, shuffled copy has the same features,
    # and a unit feature's best match is itself.
    cloud, kp = reference_cloud
    ref = ReferenceObservation.from_encoder(encoder, cloud, kp)
    perm = np.random.default_rng(1).permutation(len(cloud))
    moved = (cloud[perm] * 1.25 + np.array([0.3, -0.2, 0.1])).astype(np.float32)
    found = identify_keypoints(encoder, ref, moved, similarity_threshold=0.99)
    np.testing.assert_array_equal(perm[found.point_index], kp)
    np.testing.assert_allclose(found.positions, moved[found.point_index])
    np.testing.assert_allclose(found.similarity, 1.0, atol=1e-4)
    assert found.reliable.all()
    assert found.positions.shape == (10, 3) and found.similarity.shape == (10,) and found.point_index.shape == (10,)


def test_similarity_threshold_marks_unreliable_keypoints(encoder, reference_cloud):
    cloud, kp = reference_cloud
    ref = ReferenceObservation.from_encoder(encoder, cloud, kp)
    blob = np.random.default_rng(2).normal(size=(300, 3)).astype(np.float32) * 0.1
    everything = identify_keypoints(encoder, ref, blob, similarity_threshold=-1.0)
    assert everything.reliable.all()
    scores = ref.keypoint_features @ encode_cloud(encoder, blob).T
    np.testing.assert_allclose(everything.similarity, scores.max(axis=1), rtol=1e-5)
    np.testing.assert_array_equal(everything.point_index, scores.argmax(axis=1))
    threshold = float(np.median(everything.similarity))
    found = identify_keypoints(encoder, ref, blob, similarity_threshold=threshold)
    np.testing.assert_array_equal(found.reliable, everything.similarity >= threshold)
    assert 0 < found.reliable.sum() < 10
    np.testing.assert_array_equal(found.point_index, everything.point_index)


def test_identification_refuses_an_encoder_of_another_size(reference_cloud):
    cloud, kp = reference_cloud
    ref = ReferenceObservation(cloud, kp, np.ones((10, 8), np.float32) / np.sqrt(8))
    with pytest.raises(KeypointReferenceError, match="d=16"):
        identify_keypoints(PointNet2Encoder(TINY), ref, cloud, similarity_threshold=0.5)


def test_geometric_baseline_is_exact_on_a_rigidly_moved_copy(reference_cloud):
    cloud, kp = reference_cloud
    perm = np.random.default_rng(3).permutation(len(cloud))
    rot = rotation(2.1, 0.4)
    moved = cloud[perm] @ rot.T + np.array([1.0, 2.0, -0.5])
    found = identify_keypoints_geometric(cloud, kp, moved)
    np.testing.assert_array_equal(perm[found.point_index], kp)
    np.testing.assert_allclose(found.similarity, 0.0, atol=1e-6)


def test_principal_frame_is_right_handed_and_follows_the_cloud(reference_cloud):
    cloud, _ = reference_cloud
    centre, axes = principal_frame(cloud)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-10)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    rot = rotation(-0.7, 0.3)
    moved_centre, moved_axes = principal_frame(cloud @ rot.T + 1.0)
    np.testing.assert_allclose(moved_axes, axes @ rot.T, atol=1e-8)
    np.testing.assert_allclose(moved_centre, centre @ rot.T + 1.0)


def test_geometric_baseline_degrades_on_deformation(reference_cloud):
    cloud, kp = reference_cloud
    bent, kp2 = synthetic_sheet(300, bend=0.0, twist=-0.8, rng=np.random.default_rng(4))
    found = identify_keypoints_geometric(cloud, kp, bent)
    error = np.linalg.norm(found.positions - bent[kp2], axis=1)
    assert 0.0 < error.mean() < 0.2


def test_project_keypoints_pinhole():
    k = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    camera_to_base = np.eye(4)
    camera_to_base[:3, 3] = [0.0, 0.0, 1.0]  # camera 1 m above the base origin, looking along base +z
    points = np.array([[0.0, 0.0, 2.0], [0.1, -0.2, 3.0], [0.0, 0.0, 0.5]])
    uv = project_keypoints(points, camera_to_base, k)
    np.testing.assert_allclose(uv[0], [320, 240])
    np.testing.assert_allclose(uv[1], [320 + 600 * 0.1 / 2.0, 240 - 600 * 0.2 / 2.0])
    assert np.isnan(uv[2]).all()
    # A rotated camera: base point straight ahead of it lands on the principal point.
    rot = rotation(0.5, 0.2)
    camera_to_base[:3, :3] = rot
    ahead = camera_to_base[:3, 3] + rot @ np.array([0.0, 0.0, 1.5])
    np.testing.assert_allclose(project_keypoints(ahead[None], camera_to_base, k), [[320, 240]], atol=1e-9)
    with pytest.raises(ValueError, match="camera_to_base"):
        project_keypoints(points, np.eye(3), k)


def test_a_local_search_keeps_each_keypoint_among_its_candidates(encoder, reference_cloud):
    cloud, kp = reference_cloud
    ref = ReferenceObservation.from_encoder(encoder, cloud, kp)
    candidates = np.zeros((10, len(cloud)), bool)
    candidates[:5, :] = True  # keypoints 0-4 anywhere: their own point wins, as without candidates
    others = np.setdiff1d(np.arange(len(cloud)), kp)
    candidates[5:8, others[:20]] = True  # 5-7 only among 20 non-keypoint points
    found = identify_keypoints(encoder, ref, cloud, 0.5, candidates=candidates)  # 8-9: none, whole cloud
    np.testing.assert_array_equal(found.point_index[:5], kp[:5])
    assert set(found.point_index[5:8].tolist()) <= set(others[:20].tolist())
    scores = ref.keypoint_features[5:8] @ encode_cloud(encoder, cloud)[others[:20]].T
    np.testing.assert_array_equal(found.point_index[5:8], others[:20][scores.argmax(axis=1)])
    np.testing.assert_array_equal(found.point_index[8:], kp[8:])
    with pytest.raises(ValueError, match="candidates must be"):
        identify_keypoints(encoder, ref, cloud, 0.5, candidates=candidates[:, :5])
