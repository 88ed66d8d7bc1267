"""Per-stage seeds: every stage derives its own from the root ``seed`` in params.yaml."""

import zlib


def stage_seed(root_seed: int, stage: str) -> int:
    """A stage's own seed, derived from the root seed and the stage name (stable across runs)."""
    return (root_seed * 1_000_003 + zlib.crc32(stage.encode())) % 2**32
