"""DexKnot: keypoint correspondence + diffusion transformer policy for dexterous bag knotting."""

__version__ = "0.1.0"
