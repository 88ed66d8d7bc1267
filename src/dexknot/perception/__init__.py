"""Perception: bag segmentation, point tracking, RGB-D geometry and clouds (stage ``track``,
with its quality metrics and report), the robot self-filter and the online keypoints the
policies observe in closed loop."""
