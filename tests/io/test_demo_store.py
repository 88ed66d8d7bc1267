"""The demo replay store: layout round trip, statistics and the documented errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from dexknot.io.demo_store import DemoStore, DemoStoreError, normalizer_stats, write_demo_store


def _arrays(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    action = rng.normal(size=(n, 26))
    action[:, 5] = 1.25
    return {"keypoints": rng.normal(size=(n, 10, 3)), "keypoints_valid": np.ones((n, 10), bool),
            "state": rng.normal(size=(n, 26)), "action": action, "pointcloud": rng.normal(size=(n, 8, 3)),
            "image": rng.integers(0, 256, size=(n, 4, 6, 3), dtype=np.uint8)}


def _write(path: Path, arrays: dict[str, np.ndarray], ends: list[int]) -> Path:
    episodes = [{"episode_id": f"e{i}", "split": "train" if i else "val", "n_steps": 0} for i in range(len(ends))]
    return write_demo_store(path, arrays, ends, episodes, {"keypoint_source": "track"},
                            normalizer_stats(arrays, eps=1e-4), chunk_steps=3, compression_level=3)


def test_round_trip_with_episode_slices(tmp_path: Path) -> None:
    arrays = _arrays(7)
    store = DemoStore.open(_write(tmp_path / "demos", arrays, [3, 7]))
    assert store.n_steps == 7 and store.episode_slice(1) == slice(3, 7)
    np.testing.assert_allclose(store.data["action"][store.episode_slice(1)], arrays["action"][3:], rtol=1e-6)
    assert store.split_indices("val") == [0] and store.attrs["keypoint_source"] == "track"
    stats = store.policy_stats(["action", "pointcloud"])
    assert np.asarray(stats["pointcloud"]["min"]).shape == (3,)
    np.testing.assert_allclose(stats["pointcloud"]["max"], arrays["pointcloud"].max(axis=(0, 1)))
    assert store.normalizer["fields"]["action"]["constant"][5] is True
    assert sum(store.normalizer["fields"]["action"]["constant"]) == 1


def test_bad_boundaries_and_missing_parts_are_named(tmp_path: Path) -> None:
    with pytest.raises(DemoStoreError, match="increase strictly"):
        _write(tmp_path / "a", _arrays(7), [4, 4])
    with pytest.raises(DemoStoreError, match="'state' has 6 steps"):
        _write(tmp_path / "b", {**_arrays(7), "state": np.zeros((6, 26))}, [3, 7])
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    path = _write(tmp_path / "c", _arrays(7), [3, 7])
    shutil.rmtree(path / "replay.zarr" / "data" / "image")
    with pytest.raises(DemoStoreError, match="data/image is missing"):
        DemoStore.open(path)
    with pytest.raises(DemoStoreError, match="demo store not found"):
        DemoStore.open(tmp_path / "absent")


def test_damaged_normaliser_file_is_named(tmp_path: Path) -> None:
    """Issue 21.5: damaged store files raised bare JSONDecodeErrors."""
    from dexknot.io.demo_store import NORMALIZER_FILE

    path = _write(tmp_path / "demos", _arrays(7), [3, 7])
    (path / NORMALIZER_FILE).write_text('{"fields": ')
    with pytest.raises(DemoStoreError, match=rf"{NORMALIZER_FILE}: damaged, not valid JSON"):
        DemoStore.open(path)
