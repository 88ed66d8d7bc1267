"""DVC stage `pairs`: frame pairs of the track store kept with probability p_m (data/pairs/pairs.npz)."""

from dexknot.config import Params
from dexknot.core.seeds import stage_seed
from dexknot.correspondence.pairs_stage import PairsError, run_pairs
from dexknot.io.track_store import TrackStoreError
from dexknot.pipeline import UserFacingError, run_stage


def pairs_stage(params: Params, run) -> dict:
    cfg = params.pairs
    try:
        return run_pairs(params.track.out_dir, cfg.out_dir, cfg.p_m, stage_seed(params.seed, "pairs"),
                         cfg.exclude_deformations, cfg.min_valid_keypoints)
    except (PairsError, TrackStoreError) as exc:
        raise UserFacingError(str(exc)) from exc


if __name__ == "__main__":
    run_stage("pairs", pairs_stage)
