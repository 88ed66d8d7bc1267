"""The trained encoder as the ``train_encoder`` stage writes it (``models/encoder/``).

A bundle is a folder, written atomically (temp folder, then rename):

- ``encoder.safetensors``: weights + architecture (:func:`dexknot.correspondence.pointnet2.save_encoder`;
  read without executing code);
- ``reference.npz``: the reference observation (cloud, 10 keypoint indices, their features;
  :class:`~dexknot.correspondence.identification.ReferenceObservation`);
- ``config.json``: ``{"format_version", "encoder" (the resolved params section),
  "architecture" (PointNet2Config), "reference" ({video_id, frame, keypoints_3d}),
  "training" (split, pair counts, best epoch)}``.

:func:`load_bundle` rebuilds the encoder and the reference, and refuses a bundle whose
architecture differs from the expected one, or whose reference features do not come from
an encoder of the same feature size, naming the mismatch.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dexknot.core.errors import CheckpointError
from dexknot.correspondence.identification import KeypointReferenceError, ReferenceObservation
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder, load_encoder, save_encoder
from dexknot.io.atomic import atomic_directory

FORMAT_VERSION = 1
WEIGHTS_FILE = "encoder.safetensors"
REFERENCE_FILE = "reference.npz"
CONFIG_FILE = "config.json"


@dataclass
class EncoderBundle:
    encoder: PointNet2Encoder
    reference: ReferenceObservation
    config: dict[str, Any]


def save_bundle(path: str | Path, encoder: PointNet2Encoder, reference: ReferenceObservation,
                config: Mapping[str, Any]) -> Path:
    """Write the bundle folder ``path`` (see the module docstring); ``config`` is JSON-serialisable."""
    path = Path(path)
    with atomic_directory(path) as tmp:
        save_encoder(tmp / WEIGHTS_FILE, encoder, {"bundle_format_version": FORMAT_VERSION})
        reference.save(tmp / REFERENCE_FILE)
        document = {"format_version": FORMAT_VERSION, "architecture": encoder.config.to_dict(), **config}
        (tmp / CONFIG_FILE).write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    return path


def load_bundle(path: str | Path, expected: PointNet2Config | None = None,
                map_location: str = "cpu") -> EncoderBundle:
    """The encoder (eval mode), reference observation and config of a bundle folder.

    Raises:
        CheckpointError: a file is missing or unreadable, the architecture differs from
            ``expected`` (every differing field named), or the reference features have
            another size than the encoder's output.
    """
    path = Path(path)
    config_path = path / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{config_path}: missing (run the train_encoder stage: dvc repro train_encoder)")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{config_path}: not valid JSON ({exc})") from None
    if config.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{config_path}: field 'format_version' is {config.get('format_version')!r}, "
                              f"expected {FORMAT_VERSION}")
    encoder = load_encoder(path / WEIGHTS_FILE, expected, map_location)
    try:
        reference = ReferenceObservation.load(path / REFERENCE_FILE)
    except KeypointReferenceError as exc:
        raise CheckpointError(str(exc)) from None
    d_ref = reference.keypoint_features.shape[1]
    if d_ref != encoder.config.feature_dim:
        raise CheckpointError(f"{path / REFERENCE_FILE}: keypoint_features have d={d_ref} but "
                              f"{path / WEIGHTS_FILE} has feature_dim={encoder.config.feature_dim}")
    return EncoderBundle(encoder, reference, config)
