"""Deploying a trained policy: the bundle, its targets and the deploy stage's work."""
