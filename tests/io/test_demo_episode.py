"""The HDF5 demonstration episode format: round trip, determinism and every malformed case."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from dexknot.core.camera import Intrinsics
from dexknot.core.joints import JOINT_LIMITS, JOINT_NAMES, N_JOINTS
from dexknot.io.demo_episode import (DemoEpisode, DemoEpisodeError, DemoEpisodeFile, DemoEpisodeMeta,
                                     read_demo_episode, write_demo_episode)


def small_episode(n_steps: int = 5, height: int = 24, width: int = 32, seed: int = 0,
                  with_ground_truth: bool = True) -> DemoEpisode:
    """A valid episode from small random arrays (joint values inside the limits)."""
    rng = np.random.default_rng(seed)
    low, high = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    qpos = low + (high - low) * rng.uniform(0.25, 0.75, size=(n_steps, N_JOINTS))
    meta = DemoEpisodeMeta(bag_id="tote_blue", deformation="VC", success=True, fps=10.0,
                           intrinsics=Intrinsics(fx=30.0, fy=30.0, cx=width / 2, cy=height / 2,
                                                 width=width, height=height),
                           depth_scale=0.001, camera_to_base=np.eye(4), source="test")
    return DemoEpisode(
        meta=meta, qpos=qpos, action=np.clip(qpos + 0.01, low, high),
        head_rgb=rng.integers(0, 256, size=(n_steps, height, width, 3), dtype=np.uint8),
        head_depth=rng.integers(400, 900, size=(n_steps, height, width), dtype=np.uint16),
        timestamps=np.arange(n_steps) / meta.fps,
        keypoints_3d_gt=rng.normal(size=(n_steps, 10, 3)) if with_ground_truth else None)


@pytest.fixture
def episode_file(tmp_path: Path) -> Path:
    return write_demo_episode(tmp_path / "episode_000.hdf5", small_episode())


def test_round_trip_is_exact(episode_file: Path) -> None:
    expected = small_episode()
    loaded = read_demo_episode(episode_file)
    assert loaded.n_steps == 5
    for name in ("qpos", "action", "head_rgb", "head_depth", "timestamps", "keypoints_3d_gt"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(expected, name), err_msg=name)
    assert loaded.head_rgb.dtype == np.uint8 and loaded.head_depth.dtype == np.uint16
    assert loaded.meta.deformation == "VC" and loaded.meta.success is True
    assert loaded.meta.intrinsics == expected.meta.intrinsics
    np.testing.assert_array_equal(loaded.meta.camera_to_base, np.eye(4))


def test_frames_are_read_one_at_a_time(episode_file: Path) -> None:
    expected = small_episode()
    with DemoEpisodeFile(episode_file) as episode:
        np.testing.assert_array_equal(episode.rgb(3), expected.head_rgb[3])
        np.testing.assert_array_equal(episode.depth(4), expected.head_depth[4])
        with h5py.File(episode_file, "r") as raw:
            assert raw["observations/images/head_rgb"].chunks == (1, 24, 32, 3)
            assert raw["observations/images/head_rgb"].compression == "gzip"


def test_ground_truth_is_optional(tmp_path: Path) -> None:
    path = write_demo_episode(tmp_path / "e.hdf5", small_episode(with_ground_truth=False))
    assert read_demo_episode(path).keypoints_3d_gt is None


def test_writing_is_byte_identical(tmp_path: Path) -> None:
    first = write_demo_episode(tmp_path / "a.hdf5", small_episode())
    second = write_demo_episode(tmp_path / "b.hdf5", small_episode())
    assert first.read_bytes() == second.read_bytes()


def test_writer_leaves_no_partial_file(tmp_path: Path) -> None:
    episode = small_episode()
    bad = DemoEpisode(**{**episode.__dict__, "qpos": episode.qpos[:, :20]})
    with pytest.raises(DemoEpisodeError):
        write_demo_episode(tmp_path / "e.hdf5", bad)
    assert list(tmp_path.iterdir()) == []


def _replace(name: str, value: np.ndarray) -> Callable[[h5py.File], None]:
    def edit(handle: h5py.File) -> None:
        del handle[name]
        handle.create_dataset(name, data=value)
    return edit


def _set_attr(key: str, value: object) -> Callable[[h5py.File], None]:
    def edit(handle: h5py.File) -> None:
        handle.attrs[key] = value
    return edit


def _with_joint(dataset: str, step: int, joint: int, value: float) -> Callable[[h5py.File], None]:
    def edit(handle: h5py.File) -> None:
        values = handle[dataset][()]
        values[step, joint] = value
        handle[dataset][...] = values
    return edit


GOOD = small_episode()

MALFORMED = [
    ("missing qpos", lambda h: h.__delitem__("observations/qpos"), "/observations/qpos", "missing dataset"),
    ("missing action", lambda h: h.__delitem__("action"), "/action", "missing dataset"),
    ("missing rgb", lambda h: h.__delitem__("observations/images/head_rgb"), "/observations/images/head_rgb",
     "missing dataset"),
    ("missing depth", lambda h: h.__delitem__("observations/images/head_depth"),
     "/observations/images/head_depth", "missing dataset"),
    ("missing timestamps", lambda h: h.__delitem__("timestamps"), "/timestamps", "missing dataset"),
    ("action too short", _replace("action", GOOD.action[:4]), "/action", "length mismatch"),
    ("rgb too short", _replace("observations/images/head_rgb", GOOD.head_rgb[:3]),
     "/observations/images/head_rgb", "length mismatch"),
    ("depth too long", _replace("observations/images/head_depth", np.concatenate([GOOD.head_depth] * 2)),
     "/observations/images/head_depth", "length mismatch"),
    ("timestamps too short", _replace("timestamps", GOOD.timestamps[:2]), "/timestamps", "shape"),
    ("depth as float metres", _replace("observations/images/head_depth", GOOD.head_depth / 1000.0),
     "/observations/images/head_depth", "uint16"),
    ("rgb as float", _replace("observations/images/head_rgb", GOOD.head_rgb.astype(np.float32)),
     "/observations/images/head_rgb", "uint8"),
    ("rgb wrong size", _replace("observations/images/head_rgb", GOOD.head_rgb[:, :20]),
     "/observations/images/head_rgb", "shape"),
    ("qpos as integers", _replace("observations/qpos", np.zeros((5, 26), np.int64)), "/observations/qpos",
     "float"),
    ("qpos with 14 joints", _replace("observations/qpos", GOOD.qpos[:, :14]), "/observations/qpos", "shape"),
    ("nan joint", _with_joint("observations/qpos", 2, 3, np.nan), "/observations/qpos", "non-finite"),
    ("inf action", _with_joint("action", 1, 0, np.inf), "/action", "non-finite"),
    ("joint beyond limit", _with_joint("observations/qpos", 4, 3, 2.5), "/observations/qpos",
     "left_arm_j4 at step 4"),
    ("finger below limit", _with_joint("action", 0, 25, -0.2), "/action", "right_hand_little"),
    ("timestamps not increasing", _replace("timestamps", np.array([0.0, 0.1, 0.1, 0.3, 0.4])), "/timestamps",
     "increase"),
    ("ground truth wrong shape", _replace("ground_truth/keypoints_3d", np.zeros((5, 9, 3))),
     "/ground_truth/keypoints_3d", "shape"),
    ("unknown deformation", _set_attr("deformation", "XX"), "attrs:deformation", "unknown deformation label"),
    ("missing fps", lambda h: h.attrs.__delitem__("fps"), "attrs:fps", "missing"),
    ("negative fps", _set_attr("fps", -10.0), "attrs:fps", "positive"),
    ("missing intrinsics", lambda h: h.attrs.__delitem__("intrinsics_fx"), "attrs:intrinsics_fx", "missing"),
    ("non-rigid extrinsics", _set_attr("camera_to_base", np.diag([2.0, 2.0, 2.0, 1.0])), "attrs:camera_to_base",
     "rotation"),
    ("success not boolean", _set_attr("success", "yes"), "attrs:success", "boolean"),
    ("wrong version", _set_attr("format_version", 7), "attrs:format_version", "expected 1"),
    # Issue 21.5: a text version raised a bare ValueError.
    ("version as text", _set_attr("format_version", "one"), "attrs:format_version", "expected 1, got 'one'"),
    # Issue 21.7: numpy scalars were printed as np.float64(nan).
    ("nan depth scale", _set_attr("depth_scale", np.float64(np.nan)), "attrs:depth_scale", "got nan"),
    # Issue 21.6: joints in another order were accepted.
    ("joints reordered", lambda h: h["observations/qpos"].attrs.__setitem__(
        "joint_names", np.array([JOINT_NAMES[1], JOINT_NAMES[0], *JOINT_NAMES[2:]], dtype=h5py.string_dtype())),
     "/observations/qpos:joint_names", "column 0 is 'left_arm_j2'"),
    ("unknown joint", lambda h: h["observations/qpos"].attrs.__setitem__(
        "joint_names", np.array(["elbow", *JOINT_NAMES[1:]], dtype=h5py.string_dtype())),
     "/observations/qpos:joint_names", "unknown ['elbow']"),
]


@pytest.mark.parametrize(("case", "edit", "field", "words"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_importer_rejects_malformed_file(episode_file: Path, case: str, edit: Callable[[h5py.File], None],
                                         field: str, words: str) -> None:
    with h5py.File(episode_file, "a") as handle:
        edit(handle)
    with pytest.raises(DemoEpisodeError) as error:
        read_demo_episode(episode_file)
    assert error.value.field == field, case
    assert words in error.value.problem, (case, error.value.problem)
    assert str(episode_file) in str(error.value)


def test_limit_tolerance_admits_rounding(episode_file: Path) -> None:
    with h5py.File(episode_file, "a") as handle:
        _with_joint("observations/qpos", 0, 3, JOINT_LIMITS[3, 1] + 1e-5)(handle)
    with pytest.raises(DemoEpisodeError):
        read_demo_episode(episode_file)
    assert read_demo_episode(episode_file, limit_tolerance=1e-4).n_steps == 5


def test_not_hdf5_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "e.hdf5"
    path.write_text("not hdf5")
    with pytest.raises(DemoEpisodeError, match="not a readable HDF5 file"):
        read_demo_episode(path)


def test_corrupt_image_chunk_is_named(episode_file: Path) -> None:
    """Issue 21.5: a corrupt gzip chunk raised an OSError naming neither the file nor the dataset."""
    with h5py.File(episode_file, "r") as handle:
        info = handle["observations/images/head_rgb"].id.get_chunk_info(2)
    with open(episode_file, "r+b") as raw:
        raw.seek(info.byte_offset + info.size // 2)
        raw.write(b"\xff" * 16)
    with DemoEpisodeFile(episode_file) as episode:
        episode.rgb(1)
        with pytest.raises(DemoEpisodeError) as error:
            episode.rgb(2)
        assert error.value.field == "/observations/images/head_rgb" and "step 2" in error.value.problem
        with pytest.raises(DemoEpisodeError, match="whole dataset"):
            episode.read()
