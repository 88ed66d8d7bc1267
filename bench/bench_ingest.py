"""Ingest throughput: frames/s of 640x480 RGB-D folder recordings into the zarr store,
with one worker and with all cores. Writes reports/bench/ingest.json."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from common import write_result  # noqa: E402

from dexknot.core.camera import Intrinsics
from dexknot.io.ingest import discover_recordings, ingest_recordings  # noqa: E402
from dexknot.io.recording import Annotations, RecordingMeta, write_folder_recording  # noqa: E402

N_VIDEOS = 4
N_FRAMES = 20
WIDTH, HEIGHT = 640, 480


def make_realistic_recording(path: Path, seed: int) -> None:
    """Smooth textured colour and depth (like a table scene), so compression behaves as on real data."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    rgb, depth = [], []
    for t in range(N_FRAMES):
        shade = (128 + 60 * np.sin((u + 3 * t) / 17.0) * np.cos(v / 23.0)).astype(np.uint8)
        frame = np.stack([shade, np.roll(shade, 40, 1), 255 - shade], axis=-1)
        frame = np.clip(frame + rng.integers(-8, 8, frame.shape), 0, 255).astype(np.uint8)
        rgb.append(frame)
        depth.append((700 + 0.3 * v + rng.normal(0, 2, v.shape)).astype(np.uint16))
    meta = RecordingMeta(bag_id="bench", deformation="VC", fps=10.0,
                         intrinsics=Intrinsics(615.0, 615.0, WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT),
                         depth_scale=0.001, camera_to_base=np.eye(4), source="bench")
    keypoints = np.stack([np.linspace(100, 500, 10), np.full(10, 240.0)], axis=1)
    write_folder_recording(path, meta, np.stack(rgb), np.stack(depth), Annotations(keypoints))


def main() -> None:
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        recordings = Path(tmp) / "recordings"
        for index in range(N_VIDEOS):
            make_realistic_recording(recordings / f"bench_{index:02d}", seed=index)
        for label, workers in (("one_core", 1), ("all_cores", os.cpu_count() or 1)):
            start = time.perf_counter()
            report = ingest_recordings(discover_recordings(recordings), Path(tmp) / f"store_{label}", workers=workers,
                                       progress=False)
            seconds = time.perf_counter() - start
            results[label] = {"workers": workers, "frames": report.n_frames, "seconds": round(seconds, 3),
                              "frames_per_second": round(report.n_frames / seconds, 1),
                              "frames_per_second_per_core": round(report.n_frames / seconds / workers, 1)}
    path = write_result("ingest", {"resolution": [WIDTH, HEIGHT], "videos": N_VIDEOS,
                                   "frames_per_video": N_FRAMES, **results})
    print(path.read_text())


if __name__ == "__main__":
    main()
