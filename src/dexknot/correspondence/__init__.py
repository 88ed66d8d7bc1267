"""Correspondence data: frame pairs and datasets for the shape-agnostic encoder."""
