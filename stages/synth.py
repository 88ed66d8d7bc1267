"""DVC stage `synth`: the simulated bag world writes manual-deformation recordings (data/raw/recordings/).

A lab with its own recordings sets ``synth.enabled: false`` (and ``ingest.recordings_dir`` to
its folder): the stage then writes an empty folder and figures that say so.
"""

from pathlib import Path

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.sim.preview import make_previews
from dexknot.sim.synth import run_synth


def synth_stage(params: Params, run) -> dict:
    cfg = params.synth
    summary = run_synth(cfg, Path(cfg.out_dir), seed=stage_seed(params.seed, "synth"), knot=params.knot)
    if summary["n_failed"] > 0:
        raise UserFacingError(f"{summary['n_failed']} videos stayed unstable after {cfg.max_retries} retries: "
                              f"{summary['failed']} (see synth.physics, synth.max_handle_stretch)")
    figures = make_previews(Path(cfg.out_dir) / "recordings", cfg.figures_dir)
    for figure in figures.values():
        run.log_artifact(figure, "figures")
    timing = summary["timing"]
    return {"videos": summary["n_videos"], "frames": summary["n_frames"],
            "frames_per_second": round(timing["frames_per_second"], 2), "wall_seconds": round(timing["wall_seconds"], 1),
            "regenerated_videos": sum(1 for video in summary["videos"] if video["attempts"] > 1)}


if __name__ == "__main__":
    run_stage("synth", synth_stage)
