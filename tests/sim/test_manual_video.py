import numpy as np

from dexknot.sim.camera import LABEL_HAND, LABEL_LEFT_HANDLE, LABEL_RIGHT_HANDLE, project


def test_rendering_and_depth_agree_with_keypoints(videos):
    """Projected 3-D keypoints land on their handle in the labels, at the rendered depth."""
    checked = 0
    for label, video in videos.items():
        gt = video.ground_truth
        intr = video.meta.intrinsics
        uv, z = project(gt["keypoints_3d"].astype(np.float64), intr, video.meta.camera_to_base)
        np.testing.assert_allclose(uv, gt["keypoints_2d"], atol=1e-3)
        depth_m = gt["depth_clean"].astype(np.float64) / 1000.0
        for t in range(len(uv)):
            for k in np.flatnonzero(gt["visible"][t]):
                u, v = np.rint(uv[t, k]).astype(int)
                expected = LABEL_LEFT_HANDLE if k < 5 else LABEL_RIGHT_HANDLE
                window = gt["masks"][t, v - 1:v + 2, u - 1:u + 2]
                assert expected in window, f"{label} t={t} kp={k}: not on its handle"
                # Where the handle is rendered next to the keypoint, its surface lies within the
                # rod's half-width (plus depth rounding) of the keypoint's depth.
                on_handle = depth_m[t, v - 1:v + 2, u - 1:u + 2][window == expected]
                assert np.abs(on_handle - z[t, k]).min() < 0.012, f"{label} t={t} kp={k}"
                checked += 1
        # Occluded keypoints have something in front of them, or their handle is not rendered there.
        for t, k in zip(*np.nonzero(~gt["visible"])):
            u, v = np.rint(uv[t, k]).astype(int)
            if 1 <= u < intr.width - 1 and 1 <= v < intr.height - 1:
                expected = LABEL_LEFT_HANDLE if k < 5 else LABEL_RIGHT_HANDLE
                hidden = 0 < depth_m[t, v, u] < z[t, k] - 0.01
                assert hidden or expected not in gt["masks"][t, v - 1:v + 2, u - 1:u + 2]
    assert checked > 50


def test_masks_have_every_part_and_hands_occlude(hand_video):
    gt = hand_video.ground_truth
    for label in (1, LABEL_LEFT_HANDLE, LABEL_RIGHT_HANDLE, LABEL_HAND):
        assert (gt["masks"][0] == label).sum() > 50
    intr = hand_video.meta.intrinsics
    uv = np.rint(gt["keypoints_2d"]).astype(int)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < intr.width) & (uv[..., 1] >= 0) & (uv[..., 1] < intr.height)
    t, k = np.nonzero(inside)
    under_hand = gt["masks"][t, uv[t, k, 1], uv[t, k, 0]] == LABEL_HAND
    # A keypoint with the hand drawn on it is never reported visible.
    assert not gt["visible"][t[under_hand], k[under_hand]].any()


def test_handle_length_stays_within_a_few_percent(videos):
    for video in videos.values():
        assert np.abs(video.ground_truth["handle_stretch"]).max() < 0.05


def test_flat_states_cover_more_pixels_per_handle(videos):
    """Ribbons (TF, IF) look flat: more handle pixels than the same handles as ropes."""
    def handle_pixels(video):
        masks = video.ground_truth["masks"]
        return ((masks == LABEL_LEFT_HANDLE) | (masks == LABEL_RIGHT_HANDLE)).sum(axis=(1, 2)).mean()
    rope = [handle_pixels(videos[k]) for k in ("VC", "HC", "DC")]
    flat = [handle_pixels(videos[k]) for k in ("TF", "IF")]
    assert min(flat) > max(rope) and np.mean(flat) > 1.5 * np.mean(rope)


def test_depth_is_millimetres_with_holes(videos):
    video = videos["HC"]
    depth = video.depth
    clean = video.ground_truth["depth_clean"]
    assert depth.dtype == np.uint16 and video.meta.depth_scale == 0.001
    both = (depth > 0) & (clean > 0)
    diff = depth[both].astype(float) - clean[both]
    assert 0.3 < np.abs(diff).mean() < 10  # D435-like noise of a few mm
    assert ((depth == 0) & (clean > 0)).mean() > 0.001  # missing pixels
