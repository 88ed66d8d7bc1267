"""DVC stage `train_encoder`: PointNet++ encoder trained with InfoNCE on the pairs (models/encoder/),
with the correspondence report (reports/encoder.json, reports/metrics/encoder.json, figures)."""

from dexknot.config import Params
from dexknot.core.errors import CheckpointError
from dexknot.core.seeds import stage_seed
from dexknot.correspondence.track_pairs import EncoderDataError
from dexknot.io.track_store import TrackStoreError
from dexknot.pipeline import UserFacingError, run_stage
from dexknot.training.encoder_stage import run_train_encoder


def train_encoder_stage(params: Params, run) -> dict:
    try:
        return run_train_encoder(params, stage_seed(params.seed, "train_encoder"), run)
    except (EncoderDataError, TrackStoreError, CheckpointError) as exc:
        raise UserFacingError(str(exc)) from exc


if __name__ == "__main__":
    run_stage("train_encoder", train_encoder_stage, sections=("track", "pairs"), section="encoder",
              datasets=lambda params: {"tracks": params.track.out_dir, "pairs": params.pairs.out_dir},
              system_metrics=True)
