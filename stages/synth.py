"""DVC stage `synth`: the simulated bag world writes manual-deformation recordings (data/raw/recordings/)
and scripted expert demonstrations (data/raw/demos/)."""

from pathlib import Path

from dexknot.config import Params
from dexknot.io.atomic import atomic_write_json
from dexknot.pipeline import UserFacingError, run_stage, stage_seed
from dexknot.sim.demos import run_demos, success_table
from dexknot.sim.preview import make_episode_gif, make_previews
from dexknot.sim.synth import run_synth


def synth_stage(params: Params, run) -> dict:
    cfg = params.synth
    summary = run_synth(cfg, Path(cfg.out_dir), seed=stage_seed(params.seed, "synth"))
    if summary["n_failed"] > 0:
        raise UserFacingError(f"{summary['n_failed']} videos stayed unstable after {cfg.max_retries} retries: "
                              f"{summary['failed']} (see synth.physics, synth.max_handle_stretch)")
    figures = make_previews(Path(cfg.out_dir) / "recordings", cfg.figures_dir)
    demos = run_demos(cfg, params.robot, params.knot, Path(cfg.out_dir), seed=stage_seed(params.seed, "synth.demos"))
    if cfg.demos.enabled and demos["n_episodes"] == 0:
        raise UserFacingError("the scripted expert succeeded in no episode; see reports/metrics/expert.json "
                              "(synth.demos.expert, knot, robot params)")
    table = success_table(demos)
    table["seconds_per_attempt"] = round(demos["timing"]["seconds_per_attempt"], 2)
    atomic_write_json(cfg.demos.metrics, table)
    if demos["episodes"]:
        figures["expert_gif"] = str(make_episode_gif(Path(cfg.out_dir) / "demos" / demos["episodes"][0],
                                                     cfg.demos.figure))
    for figure in figures.values():
        run.log_artifact(figure, "figures")
    timing = summary["timing"]
    return {"videos": summary["n_videos"], "frames": summary["n_frames"],
            "frames_per_second": round(timing["frames_per_second"], 2), "wall_seconds": round(timing["wall_seconds"], 1),
            "regenerated_videos": sum(1 for video in summary["videos"] if video["attempts"] > 1),
            "demo_episodes": demos["n_episodes"], "demo_rejected": demos["n_rejected"]}


if __name__ == "__main__":
    run_stage("synth", synth_stage)
