"""DVC stage `expert`: the scripted expert demonstrates the knot in the simulated world (data/raw/demos/).

Params: ``expert`` (what is demonstrated and kept), the world it runs in (``synth.physics``,
``synth.world``, ``synth.start``, ``synth.depth_noise``, ``synth.deformation``, ``synth.catalog``),
``robot`` and ``knot``. A lab with its own demonstrations sets ``expert.enabled: false`` (and
``demos.demos_dir`` to its episodes): the stage then writes an empty folder and summary.
"""

import logging
from pathlib import Path

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.sim.catalog import load_catalog
from dexknot.sim.episode import run_expert_episode
from dexknot.sim.expert_demos import EXPERT_SEED_NAME, attempt_seed, plan_cells, run_demos, success_table
from dexknot.sim.preview import make_episode_gif, write_episode_gif, write_notice

log = logging.getLogger(__name__)


def expert_gif(params: Params, demos: dict, demo_seed: int) -> Path:
    """The GIF of the first kept episode; without one, of the first (failed) attempt, re-simulated."""
    expert = params.expert
    if demos["episodes"]:
        return make_episode_gif(Path(expert.out_dir) / demos["episodes"][0], expert.figure)
    if not expert.enabled:
        return write_notice(expert.figure, ["No expert demonstrations (expert.enabled: false):",
                                            "the pipeline reads demos.demos_dir."])
    catalog = load_catalog(params.synth.catalog)
    cells = plan_cells(expert, catalog)
    if not cells:
        raise UserFacingError("expert: no (bag, deformation) to demonstrate (expert.bags, expert.deformations)")
    cell = cells[0]
    result = run_expert_episode(catalog.bags[cell.bag_id], cell.deformation, params.synth, expert, params.robot,
                                params.knot, attempt_seed(demo_seed, cell.name, 0), render=True)
    episode = result.episode
    return write_episode_gif(episode.head_rgb, episode.head_depth, episode.meta.fps, f"{cell.name} (failed)",
                             expert.figure)


def expert_stage(params: Params, run) -> dict:
    expert = params.expert
    demo_seed = stage_seed(params.seed, EXPERT_SEED_NAME)
    demos = run_demos(params.synth, expert, params.robot, params.knot, seed=demo_seed)
    if expert.enabled and not demos["episodes"]:
        log.warning("the scripted expert kept no episode; see %s", expert.metrics)
    table = success_table(demos)
    table["seconds_per_attempt"] = round(demos["timing"]["seconds_per_attempt"], 2)
    run.log_artifact(str(expert_gif(params, demos, demo_seed)), "figures")
    return table


if __name__ == "__main__":
    run_stage("expert", expert_stage)
