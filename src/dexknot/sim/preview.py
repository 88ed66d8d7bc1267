"""A look at the synthetic data: a contact sheet PNG and a short GIF of one video.

Both read the written recordings (first frame RGB and depth, ground-truth keypoints),
so they show exactly what the pipeline gets. Keypoints are drawn filled when visible
and hollow when occluded, coloured from left-outer (0) to right-outer (9).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np

from dexknot.io.atomic import atomic_write_bytes
from dexknot.io.recording import GROUND_TRUTH_FILE

DEPTH_RANGE_M = (0.4, 1.4)  # colour-map range of the depth panels


def _keypoint_colours() -> np.ndarray:
    hues = np.linspace(0, 150, 10).astype(np.uint8)
    hsv = np.stack([hues, np.full(10, 255, np.uint8), np.full(10, 255, np.uint8)], axis=1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def draw_keypoints(rgb: np.ndarray, uv: np.ndarray, visible: np.ndarray, radius: int = 5) -> np.ndarray:
    """Copy of ``rgb`` (H, W, 3) with the 10 keypoints ``uv`` (10, 2) drawn and numbered."""
    out = np.ascontiguousarray(rgb.copy())
    for k, ((u, v), vis, col) in enumerate(zip(uv, visible, _keypoint_colours())):
        c = tuple(int(x) for x in col)
        centre = (int(round(float(u))), int(round(float(v))))
        cv2.circle(out, centre, radius, c, -1 if vis else 2, lineType=cv2.LINE_AA)
        cv2.circle(out, centre, radius, (0, 0, 0), 1, lineType=cv2.LINE_AA)
        cv2.putText(out, str(k), (centre[0] + radius, centre[1] - radius), cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1,
                    cv2.LINE_AA)
    return out


def depth_colour(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) uint16 mm -> (H, W, 3) uint8 RGB colour map; no return is black."""
    lo, hi = DEPTH_RANGE_M
    scaled = np.clip((depth_mm.astype(np.float32) / 1000.0 - lo) / (hi - lo), 0, 1)
    colour = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    colour[depth_mm == 0] = 0
    return colour


def _read_frame(recording: Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    rgb = cv2.imread(str(recording / "rgb" / f"{index:06d}.png"), cv2.IMREAD_COLOR)[..., ::-1]
    depth = cv2.imread(str(recording / "depth" / f"{index:06d}.png"), cv2.IMREAD_UNCHANGED)
    return rgb, depth


def _panel(recording: Path, index: int, gt: dict, scale: float) -> np.ndarray:
    rgb, depth = _read_frame(recording, index)
    drawn = draw_keypoints(rgb, gt["keypoints_2d"][index], gt["visible"][index])
    panel = np.concatenate([drawn, depth_colour(depth)], axis=0)
    return cv2.resize(panel, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(image.copy())
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def make_contact_sheet(recordings_dir: str | Path, out_png: str | Path, scale: float = 0.5) -> Path:
    """One cell per (bag, deformation): first-frame RGB with keypoints above its depth.

    Rows are bags, columns deformation states (first video of each pair).
    """
    recordings_dir = Path(recordings_dir)
    cells: dict[tuple[str, str], Path] = {}
    for rec in sorted(p for p in recordings_dir.iterdir() if (p / "meta.json").is_file()):
        meta = json.loads((rec / "meta.json").read_text())
        cells.setdefault((meta["bag_id"], meta["deformation"]), rec)
    if not cells:
        raise FileNotFoundError(f"{recordings_dir}: no recordings to preview")
    bags = sorted({b for b, _ in cells})
    order = ("VC", "HC", "DC", "TF", "IF")
    states = [s for s in order if any((b, s) in cells for b in bags)]
    blank = None
    rows = []
    for bag in bags:
        row = []
        for state in states:
            rec = cells.get((bag, state))
            if rec is None:
                row.append(None)
                continue
            with np.load(rec / GROUND_TRUTH_FILE) as npz:
                gt = {k: npz[k] for k in ("keypoints_2d", "visible")}
            cell = _label(_panel(rec, 0, gt, scale), f"{bag} {state}")
            blank = np.zeros_like(cell) if blank is None else blank
            row.append(cell)
        rows.append([c if c is not None else blank for c in row])
    sheet = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(sheet[..., ::-1]))
    if not ok:
        raise RuntimeError(f"{out_png}: PNG encoding failed")
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_png, buf.tobytes())
    return out_png


def make_video_gif(recording: str | Path, out_gif: str | Path, scale: float = 0.5, max_frames: int = 60) -> Path:
    """GIF of one recording: RGB with ground-truth keypoints above depth, at the recording's fps."""
    recording = Path(recording)
    meta = json.loads((recording / "meta.json").read_text())
    with np.load(recording / GROUND_TRUTH_FILE) as npz:
        gt = {k: npz[k] for k in ("keypoints_2d", "visible")}
    n = min(len(gt["visible"]), max_frames)
    frames = [_label(_panel(recording, i, gt, scale), f"{recording.name} t={i}") for i in range(n)]
    buf = io.BytesIO()
    iio.imwrite(buf, np.stack(frames), extension=".gif", duration=1000.0 / float(meta["fps"]), loop=0)
    out_gif = Path(out_gif)
    out_gif.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_gif, buf.getvalue())
    return out_gif


def write_notice(out_path: str | Path, lines: list[str], size: tuple[int, int] = (480, 160)) -> Path:
    """A picture (PNG or GIF by suffix) that says in words why a figure has nothing to show."""
    width, height = size
    image = np.full((height, width, 3), 255, np.uint8)
    for row, text in enumerate(lines):
        cv2.putText(image, text, (12, 32 + 28 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_path, iio.imwrite("<bytes>", image, extension=out_path.suffix))
    return out_path


def make_previews(recordings_dir: str | Path, figures_dir: str | Path) -> dict[str, str]:
    """Contact sheet ``synth_contact_sheet.png`` and ``synth_video.gif`` (first TF video, else the first).

    With no recordings (``synth.enabled: false``) both say so in words.
    """
    recordings_dir, figures_dir = Path(recordings_dir), Path(figures_dir)
    recs = sorted(p for p in recordings_dir.iterdir() if (p / "meta.json").is_file())
    if not recs:
        notice = ["No simulated recordings (synth.enabled: false):", "the pipeline reads ingest.recordings_dir."]
        return {"contact_sheet": str(write_notice(figures_dir / "synth_contact_sheet.png", notice)),
                "gif": str(write_notice(figures_dir / "synth_video.gif", notice))}
    sheet = make_contact_sheet(recordings_dir, figures_dir / "synth_contact_sheet.png")
    pick = next((r for r in recs if "_TF_" in r.name), recs[0])
    gif = make_video_gif(pick, figures_dir / "synth_video.gif")
    return {"contact_sheet": str(sheet), "gif": str(gif)}



def write_episode_gif(rgb: np.ndarray, depth: np.ndarray, fps: float, label: str, out_gif: str | Path,
                      scale: float = 0.5, stride: int = 2) -> Path:
    """GIF of an episode: ``rgb`` (T, H, W, 3) uint8 above ``depth`` (T, H, W) uint16 mm, every ``stride``-th step."""
    frames = []
    for step in range(0, len(rgb), stride):
        panel = np.concatenate([rgb[step], depth_colour(depth[step])], axis=0)
        panel = cv2.resize(panel, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        frames.append(_label(panel, f"{label} t={step}"))
    buf = io.BytesIO()
    iio.imwrite(buf, np.stack(frames), extension=".gif", duration=1000.0 * stride / fps, loop=0)
    out_gif = Path(out_gif)
    out_gif.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_gif, buf.getvalue())
    return out_gif


def make_episode_gif(episode_path: str | Path, out_gif: str | Path) -> Path:
    """GIF of one demonstration episode file (head RGB above depth, real time)."""
    from dexknot.io.demo_episode import read_demo_episode

    episode = read_demo_episode(episode_path)
    return write_episode_gif(episode.head_rgb, episode.head_depth, episode.meta.fps, Path(episode_path).stem, out_gif)
