"""A small track store and pair list written through the project's own writers (encoder tests).

Each video is a synthetic sheet (``dexknot.correspondence.dataset.synthetic_sheet``) deformed
differently per frame, rotated about z and shuffled, so the keypoints are known exactly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dexknot.correspondence.dataset import synthetic_sheet
from dexknot.correspondence.pairs_stage import run_pairs
from dexknot.io.track_store import video_path, write_track_index, write_tracked_video

DEFORMATIONS = ("VC", "TF")


def write_track_store(out_dir: Path, n_points: int = 160, n_frames: int = 6, bags: tuple[str, ...] = ("b1", "b2", "b3"),
                      deformations: tuple[str, ...] = DEFORMATIONS, seed: int = 0,
                      unlabelled_share: float = 0.1, with_color: bool = False) -> Path:
    """Write ``out_dir`` (index.json + videos/<bag>_<deformation>.zarr); the first frame of each
    video has all 10 keypoints labelled, the others lose a share ``unlabelled_share`` of them.
    ``with_color`` adds ``cloud_rgb`` (as ``track.cloud_colour: true`` does)."""
    rng = np.random.default_rng(seed)
    entries = []
    for bag in bags:
        for d_index, deformation in enumerate(deformations):
            video_id = f"{bag}_{deformation}"
            clouds, indices = [], []
            for t in range(n_frames):
                cloud, kp = synthetic_sheet(n_points, 0.04 + 0.05 * d_index + 0.01 * t, 0.3 * t - 0.5, rng)
                angle = rng.uniform(-0.4, 0.4)
                rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
                cloud = (cloud @ rot.T + np.array([0.6, 0.0, 0.8])).astype(np.float32)
                perm = rng.permutation(n_points)
                index = np.argsort(perm)[kp].astype(np.int32)
                if t > 0:
                    index[rng.random(len(index)) < unlabelled_share] = -1
                clouds.append(cloud[perm])
                indices.append(index)
            cloud = np.stack(clouds)
            index = np.stack(indices)
            valid = index >= 0
            kp3 = np.where(valid[..., None], np.take_along_axis(cloud, np.maximum(index, 0)[..., None], 1), np.nan)
            arrays = {"mask": np.zeros((n_frames, 4, 4), np.uint8),
                      "tracks_2d": np.zeros((n_frames, 10, 2), np.float32),
                      "visible": valid, "keypoints_3d": kp3.astype(np.float32), "keypoints_valid": valid,
                      "keypoint_index": index, "cloud": cloud, "cloud_valid": np.ones(n_frames, bool),
                      "frame_valid": np.ones(n_frames, bool)}
            if with_color:
                arrays["cloud_rgb"] = rng.integers(0, 256, cloud.shape, dtype=np.uint8)
            write_tracked_video(out_dir, video_id, {"bag_id": bag, "deformation": deformation, "n_points": n_points,
                                                    "annotation_frame": 0}, arrays, compression_level=1)
            entries.append({"video_id": video_id, "bag_id": bag, "deformation": deformation, "n_frames": n_frames,
                            "n_valid_frames": n_frames,
                            "path": str(video_path(out_dir, video_id).relative_to(out_dir))})
    write_track_index(out_dir, entries, n_points)
    return out_dir


def write_pair_list(tracks_dir: Path, out_dir: Path, p_m: float = 1.0, seed: int = 0) -> Path:
    run_pairs(tracks_dir, out_dir, p_m, seed, [], 0)
    return out_dir
