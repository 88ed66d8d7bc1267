"""DVC stage `track`: masks, keypoint tracks, clouds and 3-D keypoints of every ingested video (data/tracks/)."""

from pathlib import Path

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.io.atomic import atomic_write_json
from dexknot.io.store import read_index
from dexknot.perception.backends import BackendUnavailableError
from dexknot.perception.tracking_report import aggregate_quality, plot_error_over_time
from dexknot.perception.video_tracks import TrackError, track_videos
from dexknot.pipeline import UserFacingError, run_stage


def track_stage(params: Params, run) -> dict:
    cfg = params.track
    ingested = Path(params.ingest.out_dir)
    paths = [ingested / e["path"] for e in read_index(ingested)]
    try:
        report = track_videos(paths, cfg.out_dir, cfg, stage_seed(params.seed, "track"))
    except (TrackError, BackendUnavailableError) as exc:
        raise UserFacingError(str(exc)) from exc
    quality = aggregate_quality(report.videos)
    atomic_write_json(cfg.report, {"stats": report.stats(), "quality": quality, "videos": report.videos})
    figure = Path(cfg.figures_dir) / "tracking_error.png"
    plot_error_over_time(report.videos, figure)
    run.log_artifact(cfg.report)
    run.log_artifact(figure, "figures")
    return {**report.stats(), **({"quality": quality} if quality else {})}


if __name__ == "__main__":
    run_stage("track", track_stage, datasets=lambda params: {"ingested": params.ingest.out_dir})
