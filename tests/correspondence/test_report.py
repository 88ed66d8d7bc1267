"""Correspondence report: error summaries per deformation and the figures."""

from __future__ import annotations

import numpy as np
import torch

from dexknot.correspondence.identification import ReferenceObservation
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder
from dexknot.correspondence.report import (
    FrameResult,
    aggregate,
    evaluate_frames,
    plot_report_figures,
    summarise,
)
from dexknot.correspondence.track_pairs import TrackFrame

TINY = PointNet2Config(feature_dim=8, sa_npoints=(16, 4), sa_radii=(0.3, 0.6), sa_nsamples=(8, 8),
                       sa_mlps=((8,), (16,)), fp_mlps=((8,), (16,)), head_hidden=8)


def _result(deformation, learned, geometric):
    k = len(learned)
    return FrameResult("v", deformation, 0, {"learned": np.array(learned, float), "geometric": np.array(geometric, float)},
                       {"learned": np.zeros((k, 3)), "geometric": np.zeros((k, 3))}, np.ones(k, bool))


def test_summary_skips_unlabelled_and_counts_thresholds():
    out = summarise(np.array([1.0, 3.0, np.nan, 6.0]), [2.0, 5.0])
    assert out == {"mean_error_cm": 3.333, "median_error_cm": 3.0, "n_keypoints": 3, "within_2cm": 0.3333,
                   "within_5cm": 0.6667}
    assert summarise(np.array([np.nan]), [2.0]) == {"n_keypoints": 0}


def test_aggregate_groups_by_deformation_and_overall():
    results = [_result("VC", [1.0, 1.0], [10.0, 10.0]), _result("TF", [4.0, np.nan], [2.0, 2.0]),
               _result("VC", [3.0, 3.0], [10.0, 10.0])]
    out = aggregate(results, [2.0])
    assert list(out) == ["TF", "VC", "all"]
    assert out["VC"]["n_frames"] == 2 and out["VC"]["learned"]["mean_error_cm"] == 2.0
    assert out["TF"]["learned"]["n_keypoints"] == 1 and out["TF"]["geometric"]["within_2cm"] == 1.0
    assert out["all"]["learned"]["n_keypoints"] == 5 and out["all"]["geometric"]["mean_error_cm"] == 7.333


def test_identifying_the_reference_itself_scores_zero_and_figures_are_written(tmp_path):
    torch.manual_seed(0)
    encoder = PointNet2Encoder(TINY).eval()
    rng = np.random.default_rng(0)
    cloud = (rng.random((64, 3)) * [0.4, 0.2, 0.1]).astype(np.float32)
    kp = np.arange(0, 60, 6)
    frame = TrackFrame("v", "b", "VC", 0, cloud, kp, cloud[kp])
    reference = ReferenceObservation.from_encoder(encoder, cloud, kp)
    [result] = evaluate_frames(encoder, reference, [frame], similarity_threshold=0.5)
    np.testing.assert_allclose(result.errors_cm["geometric"], 0.0, atol=1e-4)
    # Distinct random points almost surely have distinct features: the learned argmax finds itself.
    np.testing.assert_allclose(result.errors_cm["learned"], 0.0, atol=1e-4)
    paths = plot_report_figures(encoder, {"VC": (frame, result)}, tmp_path)
    assert [p.name for p in paths] == ["encoder_feature_field.png", "encoder_identification.png"]
    assert all(p.stat().st_size > 5_000 for p in paths)
