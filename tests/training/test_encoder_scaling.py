"""The encoder scaling curve on a small synthetic track store: one encoder per pair rate through
the stages' own code, more pairs at a higher rate, the metrics and the figure."""

from __future__ import annotations

import json
import logging

from dexknot.training.encoder_scaling import run_encoder_scaling
from tests.correspondence.track_fixture import write_track_store
from tests.training.test_encoder_stage import tiny_params


def test_one_encoder_per_rate_with_its_held_out_error_and_history(tmp_path) -> None:
    logging.getLogger("pytorch_lightning").setLevel(logging.WARNING)
    write_track_store(tmp_path / "tracks")
    params = tiny_params(tmp_path, "encoder_scaling.p_m=[0.1,0.4]", "encoder_scaling.demos_dir=''",
                         f"encoder_scaling.work_dir={tmp_path / 'scaling'}",
                         f"encoder_scaling.metrics={tmp_path / 'scaling.json'}",
                         f"encoder_scaling.figure={tmp_path / 'scaling.png'}")
    result = run_encoder_scaling(params, progress=False)
    low, high = result["rates"]
    assert 0 < low["training_pairs"] < high["training_pairs"]
    for row in (low, high):
        assert row["held_out_mean_cm"] > 0 and len(row["history"]) == row["epochs_run"] == 2
        assert row["robot"]["first_frame_mean_m"] is None and row["robot"]["first_frame_episodes"] == 0
        assert (tmp_path / "scaling" / f"p_m_{row['p_m']:g}" / "encoder" / "encoder.safetensors").is_file()
    assert json.loads((tmp_path / "scaling.json").read_text()) == result
    assert (tmp_path / "scaling.png").stat().st_size > 10_000
    # The stage's own outputs (pairs.out_dir, encoder.out_dir) are not written.
    assert not (tmp_path / "pairs").exists() and not (tmp_path / "models").exists()
