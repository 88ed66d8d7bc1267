"""DVC stage `ingest`: validate raw recordings and write the canonical store (data/ingested/)."""

from dexknot.config import Params
from dexknot.io.atomic import atomic_write_json
from dexknot.io.ingest import discover_recordings, ingest_recordings
from dexknot.pipeline import run_stage


def ingest_stage(params: Params, run) -> dict:
    cfg = params.ingest
    report = ingest_recordings(discover_recordings(cfg.recordings_dir), cfg.out_dir, on_error=cfg.on_error,
                               workers=cfg.workers, frames_per_chunk=cfg.frames_per_chunk,
                               compression_level=cfg.compression_level,
                               max_rotation_error=cfg.max_rotation_error)
    atomic_write_json(cfg.report, report.to_json())
    run.log_artifact(cfg.report)
    return report.metrics()


if __name__ == "__main__":
    run_stage("ingest", ingest_stage, datasets=lambda params: {"recordings": params.ingest.recordings_dir})
