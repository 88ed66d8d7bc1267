"""Proposals from a real (untrained) encoder folder, and their measurement against ground truth."""

from __future__ import annotations

import pytest

from dexknot.annotate.proposals import ProposalError, load_proposer, measure_proposals
from dexknot.annotate.recordings import RecordingSet

from .conftest import small_track_params


def test_measure_reports_distances_per_deformation(recordings_dir, encoder_dir):
    proposer = load_proposer(encoder_dir, small_track_params(), similarity_threshold=0.5, seed=0)
    recordings = RecordingSet(recordings_dir)
    result = measure_proposals(proposer, [recordings.get(v) for v in recordings.ids], move_threshold_px=5.0)
    # only the annotated recording has a box (the whole image), so only it is measured with one
    for prompt, n in (("whole_image_prompt", 2), ("box_prompt", 1)):
        assert set(result[prompt]["encoder_proposals"]) == {"all", "VC"}
        summary = result[prompt]["encoder_proposals"]["all"]
        assert summary["n_recordings"] == n and summary["n_keypoints"] == 10 * n and summary["n_no_proposal"] == 0
        assert summary["mean_px"] < 3.0 and summary["share_beyond_threshold"] == 0.0
        assert result[prompt]["geometric_proposals"]["VC"]["n_recordings"] == n
    assert result["encoder_metadata"]["trained"] is False


def test_an_incomplete_encoder_folder_is_named(encoder_dir):
    (encoder_dir / "reference.npz").unlink()
    with pytest.raises(ProposalError, match="reference.npz"):
        load_proposer(encoder_dir, small_track_params(), similarity_threshold=0.5, seed=0)
