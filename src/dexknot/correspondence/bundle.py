"""The trained encoder as the ``train_encoder`` stage writes it (``models/encoder/``).

A bundle is a folder, written atomically (temp folder, then rename):

- ``encoder.safetensors``: weights + architecture (:func:`dexknot.correspondence.pointnet2.save_encoder`;
  read without executing code);
- ``reference.npz``: the reference observation (cloud, 10 keypoint indices, their features;
  :class:`~dexknot.correspondence.identification.ReferenceObservation`);
- ``config.json``: ``{"format_version", "encoder" (the resolved params section),
  "architecture" (PointNet2Config), "training_cloud" (:class:`TrainingCloud`: the cloud the
  encoder was trained on), "reference" ({video_id, frame, keypoints_3d}),
  "training" (split, pair counts, best epoch)}``.

The training cloud record is the protocol every user of the encoder follows (demos,
evaluation, runtime, annotation proposals; one function,
:func:`dexknot.perception.identification_cloud.identification_cloud`): a cloud built with
``source`` (``track.cloud`` of training: point count, FPS, outlier removal; the crop box is
intersected with the user's scene box), then ``n_points`` of its points drawn uniformly
without replacement (:func:`dexknot.correspondence.track_pairs.subsample_index`, as
training subsamples the track clouds); the encoder itself centres and scales every cloud
(``normalisation``, from the architecture).

What the users give the policy: per step 10 keypoints (metres, base frame) with a validity flag
and a confidence in [0, 1] (:class:`dexknot.perception.online_keypoints.KeypointStep`: 1 for a
tracked keypoint that passed the guard, the feature similarity for an identified one, 0 for one
still lost, which holds its last value). The demos store keeps the flag (``keypoints_valid``);
the policy network does not read it yet.

:func:`load_bundle` rebuilds the encoder and the reference, and refuses a bundle whose
architecture differs from the expected one, whose reference features do not come from
an encoder of the same feature size, or whose training cloud record is missing or does not
match its reference cloud, naming the mismatch.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dexknot.config.perception import CloudParams
from dexknot.core.errors import CheckpointError
from dexknot.correspondence.identification import KeypointReferenceError, ReferenceObservation
from dexknot.correspondence.pointnet2 import PointNet2Config, PointNet2Encoder, load_encoder, save_encoder
from dexknot.io.atomic import atomic_directory

# 2: config.json records the training cloud (``training_cloud``); a version-1 bundle lacks it.
FORMAT_VERSION = 2
WEIGHTS_FILE = "encoder.safetensors"
REFERENCE_FILE = "reference.npz"
CONFIG_FILE = "config.json"


@dataclass(frozen=True)
class TrainingCloud:
    """The cloud an encoder was trained on (see the module docstring).

    Attributes:
        source: the cloud the training clouds were built with (``track.cloud``): n_pc points
            by farthest point sampling after the crop and outlier removal.
        n_points: points fed to the encoder (``encoder.model.n_points``), drawn uniformly
            without replacement from the source cloud; ``<= source.n_points``.
    """

    source: CloudParams
    n_points: int

    def __post_init__(self) -> None:
        if not 1 <= self.n_points <= self.source.n_points:
            raise ValueError(f"training cloud: n_points={self.n_points} must be in 1..source.n_points="
                             f"{self.source.n_points} (encoder.model.n_points <= track.cloud.n_points)")

    def to_dict(self, encoder: PointNet2Encoder) -> dict[str, Any]:
        """The ``training_cloud`` entry of config.json; ``normalisation`` documents the encoder's own input step."""
        arch = encoder.config
        return {"source": dataclasses.asdict(self.source), "n_points": self.n_points, "subsample": SUBSAMPLE,
                "normalisation": {"normalize_input": arch.normalize_input, "target_radius": arch.target_radius}}

    @classmethod
    def from_dict(cls, data: Any, where: str) -> TrainingCloud:
        """Parse the entry written by :meth:`to_dict`; :class:`CheckpointError` names the field."""
        if not isinstance(data, Mapping):
            raise CheckpointError(f"{where}: field 'training_cloud' is missing (a bundle written before format "
                                  f"{FORMAT_VERSION}: rerun the train_encoder stage)")
        if data.get("subsample") != SUBSAMPLE:
            raise CheckpointError(f"{where}: field 'training_cloud.subsample' is {data.get('subsample')!r}, "
                                  f"expected {SUBSAMPLE!r}")
        try:
            return cls(CloudParams(**data["source"]), int(data["n_points"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where}: field 'training_cloud' is not a training cloud record ({exc})") from None


SUBSAMPLE = "uniform_without_replacement"  # how training reduces a track cloud to n_points (track_pairs)


@dataclass
class EncoderBundle:
    """A loaded bundle: the encoder (eval mode), its reference, the cloud it was trained on, config.json."""

    encoder: PointNet2Encoder
    reference: ReferenceObservation
    training_cloud: TrainingCloud
    config: dict[str, Any]


def save_bundle(path: str | Path, encoder: PointNet2Encoder, reference: ReferenceObservation,
                config: Mapping[str, Any], *, training_cloud: TrainingCloud) -> Path:
    """Write the bundle folder ``path`` (see the module docstring); ``config`` is JSON-serialisable."""
    path = Path(path)
    _check_reference_size(reference, training_cloud, path / REFERENCE_FILE, ValueError)
    with atomic_directory(path) as tmp:
        save_encoder(tmp / WEIGHTS_FILE, encoder, {"bundle_format_version": FORMAT_VERSION})
        reference.save(tmp / REFERENCE_FILE)
        document = {"format_version": FORMAT_VERSION, "architecture": encoder.config.to_dict(), **config,
                    "training_cloud": training_cloud.to_dict(encoder)}
        (tmp / CONFIG_FILE).write_text(json.dumps(document, indent=2, sort_keys=True) + "\n")
    return path


def _check_reference_size(reference: ReferenceObservation, record: TrainingCloud, where: Path,
                          error: type[Exception]) -> None:
    # The reference is a training cloud too: its features mean what they mean on clouds of that size.
    if len(reference.cloud) != record.n_points:
        raise error(f"{where}: the reference cloud has {len(reference.cloud)} points but the encoder was trained "
                    f"on {record.n_points}-point clouds (training_cloud.n_points)")


def load_bundle(path: str | Path, expected: PointNet2Config | None = None,
                map_location: str = "cpu", reference_path: str | Path | None = None) -> EncoderBundle:
    """The encoder (eval mode), reference observation, training cloud record and config of a bundle folder.

    ``reference_path``: another reference observation (.npz) to use with this encoder (default:
    the bundle's own ``reference.npz``); it is checked like the bundle's.

    Raises:
        CheckpointError: a file is missing or unreadable, the architecture differs from
            ``expected`` (every differing field named), the reference features have another
            size than the encoder's output, or the training cloud record is missing or does
            not match the reference cloud's size.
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
    record = TrainingCloud.from_dict(config.get("training_cloud"), str(config_path))
    encoder = load_encoder(path / WEIGHTS_FILE, expected, map_location)
    reference_file = Path(reference_path) if reference_path is not None else path / REFERENCE_FILE
    try:
        reference = ReferenceObservation.load(reference_file)
    except KeypointReferenceError as exc:
        raise CheckpointError(str(exc)) from None
    d_ref = reference.keypoint_features.shape[1]
    if d_ref != encoder.config.feature_dim:
        raise CheckpointError(f"{reference_file}: keypoint_features have d={d_ref} but "
                              f"{path / WEIGHTS_FILE} has feature_dim={encoder.config.feature_dim}")
    _check_reference_size(reference, record, reference_file, CheckpointError)
    return EncoderBundle(encoder, reference, record, config)
