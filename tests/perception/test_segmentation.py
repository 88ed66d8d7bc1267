"""Classical segmentation on a synthetic table scene with a textured bag and a hand."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from tests.perception.perception_synth import CX, CY, FX, FY, looking_down_camera, render_plane_depth, textured_image

from dexknot.core.camera import Intrinsics
from dexknot.perception.segmentation import (
    SegmentationPrompt,
    Segmenter,
    classical_segmenter,
)

K = Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=640, height=480)
SCALE = 0.001
T = looking_down_camera(0.6, 20.0)
TABLE = render_plane_depth(T, 0.0, SCALE)


def scene(shift: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """rgb, depth, bag mask (ground truth) and bag keypoints; the bag is moved ``shift`` px right."""
    rng_tex = textured_image(480, 640, 11)
    table = (0.35 * rng_tex + 90).astype(np.uint8)  # dull grey-ish texture
    bag_tex = textured_image(480, 640, 12).astype(np.float32)
    bag_colour = np.clip(bag_tex * [0.4, 0.2, 0.2] + [150, 20, 40], 0, 255).astype(np.uint8)  # red, textured
    bag = np.zeros((480, 640), np.uint8)
    cv2.ellipse(bag, (260 + shift, 240), (90, 60), 15, 0, 360, 1, -1)
    hand = np.zeros_like(bag)
    cv2.circle(hand, (370 + shift, 250), 35, 1, -1)
    hand[bag == 1] = 0
    rgb = table.copy()
    rgb[bag == 1] = bag_colour[bag == 1]
    rgb[hand == 1] = (225, 180, 150)  # skin
    depth = TABLE.astype(np.int32)
    depth[bag == 1] -= 50  # 5 cm above the table
    depth[hand == 1] -= 80
    depth[400:, 600:] = 0  # a patch without depth returns
    keypoints = np.array([[230 + shift, 230], [300 + shift, 250], [260 + shift, 215]], np.float64)
    return rgb, depth.astype(np.uint16), bag, keypoints


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_first_frame_from_keypoints_excludes_table_and_hand(seg_params):
    rgb, depth, gt, kps = scene(0)
    seg = classical_segmenter(seg_params, K, SCALE)
    assert isinstance(seg, Segmenter)
    mask = seg.first_frame(rgb, depth, SegmentationPrompt(points_xy=kps))
    assert mask.dtype == np.uint8 and mask.shape == gt.shape
    assert iou(mask, gt) > 0.9
    hand = np.zeros_like(gt)
    cv2.circle(hand, (370, 250), 35, 1, -1)
    hand[gt == 1] = 0
    assert mask[hand == 1].mean() < 0.02


def test_first_frame_from_box(seg_params):
    rgb, depth, gt, _ = scene(0)
    ys, xs = np.nonzero(gt)
    box = (xs.min() - 5, ys.min() - 5, xs.max() + 5, ys.max() + 5)
    # This solid bag has no thin parts, so an opening may clean the box's table strip
    # (the default 0 keeps thin handles, see ClassicalSegmenterParams.morph_radius_px).
    seg_params = dataclasses.replace(seg_params, morph_radius_px=2)
    mask = classical_segmenter(seg_params, K, SCALE).first_frame(rgb, depth, SegmentationPrompt(box=box))
    assert iou(mask, gt) > 0.9


def test_propagation_follows_the_moving_bag(seg_params):
    rgb, depth, _, kps = scene(0)
    seg = classical_segmenter(seg_params, K, SCALE)
    seg.first_frame(rgb, depth, SegmentationPrompt(points_xy=kps))
    for t in range(1, 15):
        rgb, depth, gt, _ = scene(4 * t)
        mask = seg.propagate(rgb, depth)
        assert iou(mask, gt) > 0.9, (t, iou(mask, gt))


def test_propagation_recovers_after_a_jump_beyond_the_band(seg_params):
    rgb, depth, _, kps = scene(0)
    seg = classical_segmenter(dataclasses.replace(seg_params, propagate_margin_px=3), K, SCALE)
    seg.first_frame(rgb, depth, SegmentationPrompt(points_xy=kps))
    rgb, depth, gt, _ = scene(20)  # moved 20 px in one frame; overlaps the widened old mask
    assert iou(seg.propagate(rgb, depth), gt) > 0.9


def test_errors_name_the_problem(seg_params):
    with pytest.raises(ValueError, match="neither"):
        SegmentationPrompt()
    with pytest.raises(ValueError, match="box"):
        SegmentationPrompt(box=(10, 10, 5, 20))
    with pytest.raises(ValueError, match="colour_threshold"):
        dataclasses.replace(seg_params, colour_threshold=2.0)
    seg = classical_segmenter(seg_params, K, SCALE)
    with pytest.raises(RuntimeError, match="before first_frame"):
        seg.propagate(*scene(0)[:2])
    rgb, depth, _, kps = scene(0)
    with pytest.raises(ValueError, match="rgb"):
        seg.first_frame(rgb[..., 0], depth, SegmentationPrompt(points_xy=kps))
    with pytest.raises(ValueError, match="depth"):
        seg.first_frame(rgb, depth[:10], SegmentationPrompt(points_xy=kps))
