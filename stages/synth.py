"""DVC stage `synth`: the simulated bag world writes manual-deformation recordings (data/raw/recordings/)
and scripted expert demonstrations (data/raw/demos/)."""

import logging
from pathlib import Path

from dexknot.config import Params
from dexknot.io.atomic import atomic_write_json
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.core.seeds import stage_seed
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import run_expert_episode
from dexknot.sim.expert_demos import attempt_seed, plan_cells, run_demos, success_table
from dexknot.sim.preview import make_episode_gif, make_previews, write_episode_gif
from dexknot.sim.synth import run_synth

log = logging.getLogger(__name__)


def expert_gif(cfg, params: Params, demos: dict, demo_seed: int) -> Path:
    """The GIF of the first kept episode; without one, of the first (failed) attempt, re-simulated."""
    if demos["episodes"]:
        return make_episode_gif(Path(cfg.out_dir) / "demos" / demos["episodes"][0], cfg.demos.figure)
    catalog = load_catalog(cfg.catalog)
    cells = plan_cells(cfg, catalog)
    if not cells:
        raise UserFacingError("synth.demos: no (bag, deformation) to demonstrate (synth.demos.bags, deformations)")
    cell = cells[0]
    result = run_expert_episode(catalog.bags[cell.bag_id], cell.deformation, cfg, params.robot, params.knot,
                                attempt_seed(demo_seed, cell.name, 0), render=True)
    episode = result.episode
    return write_episode_gif(episode.head_rgb, episode.head_depth, episode.meta.fps, f"{cell.name} (failed)",
                             cfg.demos.figure)


def synth_stage(params: Params, run) -> dict:
    cfg = params.synth
    summary = run_synth(cfg, Path(cfg.out_dir), seed=stage_seed(params.seed, "synth"), knot=params.knot)
    if summary["n_failed"] > 0:
        raise UserFacingError(f"{summary['n_failed']} videos stayed unstable after {cfg.max_retries} retries: "
                              f"{summary['failed']} (see synth.physics, synth.max_handle_stretch)")
    figures = make_previews(Path(cfg.out_dir) / "recordings", cfg.figures_dir)
    demo_seed = stage_seed(params.seed, "synth.demos")
    demos = run_demos(cfg, params.robot, params.knot, Path(cfg.out_dir), seed=demo_seed)
    if not demos["episodes"]:
        log.warning("the scripted expert succeeded in no episode; see %s", cfg.demos.metrics)
    table = success_table(demos)
    table["seconds_per_attempt"] = round(demos["timing"]["seconds_per_attempt"], 2)
    atomic_write_json(cfg.demos.metrics, table)
    figures["expert_gif"] = str(expert_gif(cfg, params, demos, demo_seed))
    for figure in figures.values():
        run.log_artifact(figure, "figures")
    timing = summary["timing"]
    return {"videos": summary["n_videos"], "frames": summary["n_frames"],
            "frames_per_second": round(timing["frames_per_second"], 2), "wall_seconds": round(timing["wall_seconds"], 1),
            "regenerated_videos": sum(1 for video in summary["videos"] if video["attempts"] > 1),
            "demo_episodes": demos["n_episodes"], "demo_rejected": demos["n_rejected"]}


if __name__ == "__main__":
    run_stage("synth", synth_stage)
