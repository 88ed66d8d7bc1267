"""The preprocessed demonstration store written by the ``demos`` stage (a replay buffer).

Layout under ``out_dir`` (``data/demos/`` by default), in the diffusion_policy
ReplayBuffer convention (all steps of all episodes concatenated, ``episode_ends``
marking where each episode stops)::

    replay.zarr/                 zarr v3 group
        data/keypoints           (N, 10, 3)      float32 metres, base frame: x_t (last valid value
                                                 held where the keypoint could not be lifted)
        data/keypoints_valid     (N, 10)         bool    lifted (or identified) at this step
        data/state               (N, 26)         float32 radians, joint order of dexknot.core.joints
        data/action              (N, 26)         float32 radians
        data/pointcloud          (N, n_points, 3) float32 metres, base frame (DP3 input)
        data/image               (N, h, w, 3)    uint8   head RGB, downsized (DP input)
        meta/episode_ends        (E,)            int64   exclusive end index of each episode
        attrs: store_version, keypoint_source, n_points, image_size [h, w], episodes [entry, ...]
               entry: episode_id, bag_id, deformation, success, n_steps, split ("train" / "val")
    normalizer.json              {"eps", "fields": {name: {"min", "max", "constant"}}} from the
                                 train episodes; per-dimension min/max to [-1, 1], "constant" marks
                                 dimensions whose range is below eps (only centred)

Written to a temp folder and renamed into place, so a failed run leaves the previous store.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from dexknot.core.errors import DexKnotError
from dexknot.io.atomic import atomic_directory

STORE_VERSION = 1
STORE_DIR = "replay.zarr"
NORMALIZER_FILE = "normalizer.json"
# name -> (dtype, dimension names)
FIELDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "keypoints": ("float32", ("step", "keypoint", "xyz")),
    "keypoints_valid": ("bool", ("step", "keypoint")),
    "state": ("float32", ("step", "joint")),
    "action": ("float32", ("step", "joint")),
    "pointcloud": ("float32", ("step", "point", "xyz")),
    "image": ("uint8", ("step", "v", "u", "c")),
}
# Fields with normaliser statistics, and the axes the statistics vary over (others are pooled).
NORMALIZED_FIELDS = {"action": (1,), "state": (1,), "keypoints": (1, 2), "pointcloud": (2,)}


class DemoStoreError(DexKnotError, ValueError):
    """A demo store that does not match the documented layout."""


def normalizer_stats(arrays: Mapping[str, np.ndarray], eps: float) -> dict[str, Any]:
    """Min/max statistics of the normalised fields; ``arrays[name]`` has the store's shapes.

    Returns ``{"eps": eps, "fields": {name: {"min": list, "max": list, "constant": list of bool}}}``
    with shapes (26,) for action and state, (10, 3) for keypoints, (3,) for the point cloud.
    """
    fields = {}
    for name, keep in NORMALIZED_FIELDS.items():
        values = np.asarray(arrays[name], np.float64)
        if values.shape[0] == 0:
            raise DemoStoreError(f"normaliser statistics: field {name!r} has no training steps")
        pooled = tuple(axis for axis in range(values.ndim) if axis not in keep)
        low, high = values.min(axis=pooled), values.max(axis=pooled)
        fields[name] = {"min": low.tolist(), "max": high.tolist(), "constant": ((high - low) < eps).tolist()}
    return {"eps": float(eps), "fields": fields}


def write_demo_store(out_dir: str | Path, arrays: Mapping[str, np.ndarray], episode_ends: Sequence[int],
                     episodes: Sequence[Mapping[str, Any]], attrs: Mapping[str, Any], normalizer: Mapping[str, Any],
                     chunk_steps: int, compression_level: int) -> Path:
    """Write the store atomically; ``arrays`` maps every name of :data:`FIELDS` to its (N, ...) array."""
    out_dir = Path(out_dir)
    ends = np.asarray(episode_ends, np.int64)
    n_steps = int(ends[-1]) if len(ends) else 0
    if len(ends) != len(episodes) or (len(ends) and (np.diff(ends, prepend=0) <= 0).any()):
        raise DemoStoreError(f"episode_ends {ends.tolist()} must increase strictly, one per episode "
                             f"({len(episodes)} episodes)")
    compressors = [ZstdCodec(level=compression_level)]
    with atomic_directory(out_dir) as tmp:
        root = zarr.open_group(tmp / STORE_DIR, mode="w", zarr_format=3)
        data = root.create_group("data")
        for name, (dtype, dims) in FIELDS.items():
            value = np.asarray(arrays[name], dtype=dtype)
            if value.shape[0] != n_steps:
                raise DemoStoreError(f"field {name!r} has {value.shape[0]} steps, episode_ends say {n_steps}")
            chunks = (max(1, min(chunk_steps, n_steps)), *value.shape[1:])
            data.create_array(name, data=value, chunks=chunks, compressors=compressors, dimension_names=dims)
        meta = root.create_group("meta")
        meta.create_array("episode_ends", data=ends, compressors=compressors)
        root.attrs.update({"store_version": STORE_VERSION, "episodes": [dict(e) for e in episodes], **attrs})
        (tmp / NORMALIZER_FILE).write_text(json.dumps(normalizer, indent=2, sort_keys=True) + "\n")
    return out_dir


@dataclass(frozen=True)
class DemoStore:
    """An opened store: lazy zarr arrays plus the episode table."""

    path: Path
    data: dict[str, zarr.Array]
    episode_ends: np.ndarray
    episodes: list[dict[str, Any]]
    attrs: dict[str, Any]
    normalizer: dict[str, Any]

    @classmethod
    def open(cls, path: str | Path) -> DemoStore:
        """Open ``path`` (the store's ``out_dir``); :class:`DemoStoreError` names what is missing."""
        path = Path(path)
        store = path / STORE_DIR
        if not store.is_dir():
            raise DemoStoreError(f"{store}: demo store not found (run the demos stage)")
        try:
            root = zarr.open_group(store, mode="r")
        except Exception as exc:
            raise DemoStoreError(f"{store}: not a readable zarr group ({exc})") from exc
        attrs = dict(root.attrs)
        if attrs.get("store_version") != STORE_VERSION:
            raise DemoStoreError(f"{store}: store_version {attrs.get('store_version')!r}, expected {STORE_VERSION}")
        data = {}
        for name in FIELDS:
            if f"data/{name}" not in root:
                raise DemoStoreError(f"{store}: array data/{name} is missing")
            data[name] = root[f"data/{name}"]
        if "meta/episode_ends" not in root:
            raise DemoStoreError(f"{store}: array meta/episode_ends is missing")
        normalizer_path = path / NORMALIZER_FILE
        if not normalizer_path.is_file():
            raise DemoStoreError(f"{normalizer_path}: missing")
        try:
            normalizer = json.loads(normalizer_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DemoStoreError(f"{normalizer_path}: damaged, not valid JSON ({exc}); run the demos stage again") \
                from exc
        if not isinstance(attrs.get("episodes"), list):
            raise DemoStoreError(f"{store}: attribute episodes: expected a list of episode records")
        return cls(path, data, np.asarray(root["meta/episode_ends"][:], np.int64), list(attrs["episodes"]), attrs,
                   normalizer)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def episode_slice(self, index: int) -> slice:
        """The steps of episode ``index`` in the concatenated arrays."""
        start = int(self.episode_ends[index - 1]) if index > 0 else 0
        return slice(start, int(self.episode_ends[index]))

    def split_indices(self, split: str) -> list[int]:
        """Indices of the episodes of ``split`` ("train" or "val")."""
        return [i for i, episode in enumerate(self.episodes) if episode["split"] == split]

    def policy_stats(self, fields: Sequence[str]) -> dict[str, dict[str, list]]:
        """``{field: {"min", "max"}}`` of the given fields, for ``DiffusionPolicy.set_normalizer_stats``."""
        stats = self.normalizer["fields"]
        missing = [name for name in fields if name not in stats]
        if missing:
            raise DemoStoreError(f"{self.path / NORMALIZER_FILE}: no statistics for {missing}")
        return {name: {"min": stats[name]["min"], "max": stats[name]["max"]} for name in fields}
