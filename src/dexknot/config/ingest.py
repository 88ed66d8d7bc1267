"""The knobs of recordings coming in (params.yaml ``ingest``, ``annotate``).

Validation of raw recordings into the canonical store, and the first-frame annotation of
real recordings. Composed into the params.yaml schema by :mod:`dexknot.config`.
"""

from __future__ import annotations

from dataclasses import dataclass

from dexknot.config.schema import param


@dataclass(frozen=True)
class IngestParams:
    """Validation of raw recordings and the canonical chunked store (``ingest`` stage)."""

    recordings_dir: str = param("data/raw/recordings",
                                help="folder of recordings: recording folders, RealSense .bag/.db3 files")
    out_dir: str = param("data/ingested", help="canonical store: videos/<id>.zarr and index.json")
    on_error: str = param("fail", choices=("fail", "skip"),
                          help="bad recording: fail the stage, or skip it with the reason in the report")
    workers: int = param(0, min=0, help="parallel processes; 0 = all cores")
    frames_per_chunk: int = param(1, min=1, help="frames per zarr chunk (1 = random frame access)")
    compression_level: int = param(3, min=1, max=22, help="zstd level of the store")
    max_rotation_error: float = param(1e-3, min=0.0, max=0.1,
                                      help="tolerance on camera_to_base rotation orthonormality")
    report: str = param("reports/ingest.json", help="per-recording report (ingested, skipped with reason)")
    metrics: str = param("reports/metrics/ingest.json", help="DVC metrics file of the stage")


@dataclass(frozen=True)
class AnnotateParams:
    """First-frame annotation of real recordings (``dexknot annotate``); clouds use ``track.*``,
    low-similarity proposals ``encoder.similarity_threshold``."""

    encoder: str = param("", help="encoder folder (encoder.safetensors + reference.npz) for proposals; "
                                  "empty = no proposals (the --encoder flag overrides)")
    move_threshold_px: float = param(5.0, min=0.0, max=1000.0,
                                     help="a proposal moved farther than this (px) counts as moved, else accepted")
    device: str = param("cpu", help="torch device of the encoder")
    metrics: str = param("reports/metrics/annotate.json",
                         help="proposal accuracy on recordings with ground truth (--measure)")

