"""Perception: bag segmentation, online point tracking and RGB-D geometry (stage ``track``)."""
