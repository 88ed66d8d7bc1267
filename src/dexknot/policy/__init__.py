"""Policy-side logic: keypoint identification, normalisation, closed-loop control."""
