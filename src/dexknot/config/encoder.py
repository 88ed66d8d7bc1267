"""The knobs of the correspondence encoder and its frame pairs (params.yaml ``encoder``, ``pairs``).

:class:`InfoNCEConfig` and :class:`AugmentationConfig` are what the loss and the pair
dataset take; :class:`EncoderParams` composes them with the architecture, the optimiser,
the validation split, the reference observation and the report into the ``encoder``
section of the params.yaml schema (:mod:`dexknot.config`).

This module imports nothing heavy (no torch), so loading params stays fast. The
architecture mirrors :class:`dexknot.correspondence.pointnet2.PointNet2Config` with lists
(``dexknot.training.train_encoder.model_config`` converts it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dexknot.config.schema import DataParallelParams, param
from dexknot.core.labels import DEFORMATION_LABELS


@dataclass(frozen=True)
class InfoNCEConfig:
    """Loss knobs; ``exclusion_radius`` is in the units of the clouds given to the loss (metres)."""

    n_negatives: int = param(150, min=1, max=4096, help="m, negatives per anchor (paper: 150)")
    temperature: float = param(0.1, min=1e-3, max=10.0, help="tau (UniGarmentManip: 0.1)")
    exclusion_radius: float = param(0.01, min=0.0, max=1.0,
                                    help="points this close to the positive are never negatives (m)")
    symmetric: bool = param(False, help="average the 1->2 and 2->1 losses")

    def __post_init__(self) -> None:
        if self.n_negatives < 1:
            raise ValueError(f"InfoNCEConfig.n_negatives: expected >= 1, got {self.n_negatives}")
        if not self.temperature > 0:
            raise ValueError(f"InfoNCEConfig.temperature: expected > 0, got {self.temperature}")
        if self.exclusion_radius < 0:
            raise ValueError(f"InfoNCEConfig.exclusion_radius: expected >= 0, got {self.exclusion_radius}")


@dataclass(frozen=True)
class AugmentationConfig:
    """Per-cloud augmentation; lengths in metres."""

    enabled: bool = param(True, help="augment at all (always off for validation)")
    # A two-handled bag is symmetric under a half turn about the vertical: full rotation
    # invariance would make its left and right handles indistinguishable (held-out error
    # 11.3 cm at 180 deg vs 6.0 cm at 20 deg, same data and epochs).
    max_rotation_deg: float = param(20.0, min=0.0, max=180.0,
                                    help="uniform rotation about z within +-this (deg); keep it well below 90")
    scale_min: float = param(0.85, min=0.1, max=1.0, help="isotropic scale lower bound")
    scale_max: float = param(1.15, min=1.0, max=10.0, help="isotropic scale upper bound")
    jitter_std: float = param(0.002, min=0.0, max=0.1, help="Gaussian jitter per coordinate (m)")
    jitter_clip: float = param(0.005, min=0.0, max=0.5, help="jitter clipped to +-this (m)")
    max_dropout: float = param(0.2, min=0.0, max=0.95,
                               help="drop a uniform share in [0, this] of non-keypoint points, refilled by duplicates")

    def __post_init__(self) -> None:
        if not 0.0 < self.scale_min <= self.scale_max:
            raise ValueError(f"AugmentationConfig: need 0 < scale_min <= scale_max, got {self.scale_min}, "
                             f"{self.scale_max}")
        if not 0.0 <= self.max_dropout < 1.0:
            raise ValueError(f"AugmentationConfig.max_dropout: expected in [0, 1), got {self.max_dropout}")
        if self.jitter_std < 0 or self.jitter_clip < 0 or not 0 <= self.max_rotation_deg <= 180:
            raise ValueError("AugmentationConfig: jitter_std, jitter_clip must be >= 0 and max_rotation_deg in [0, 180]")


@dataclass(frozen=True)
class EncoderModelParams:
    """PointNet++ architecture (``encoder.model``); radii in normalised cloud units (cloud radius
    ``target_radius``). The default scale keeps the paper's d = 512 on 1024-point clouds (minutes
    on 2 CPU cores); paper scale: n_pc = 4096, ``sa_npoints: [1024, 256, 64, 16]`` (README, "Paper scale")."""

    feature_dim: int = param(512, min=1, max=4096, help="d, per-point feature size (paper: 512)")
    n_points: int = param(1024, min=16, max=1_000_000,
                          help="n_pc, points per cloud fed to the encoder; track clouds are subsampled to it "
                               "(keeping the keypoint points); must be <= track.cloud.n_points (paper: 4096; "
                               "1024 keeps CPU training in minutes)")
    use_color: bool = param(False, help="feed per-point RGB besides xyz (needs track.cloud_colour: true)")
    sa_npoints: list[int] = param([256, 64, 16, 4], min=1, max=65536,
                                  help="centres per set-abstraction level, at most n_points (a quarter per level; "
                                       "paper: [1024, 256, 64, 16] on 4096 points)")
    sa_radii: list[float] = param([0.1, 0.2, 0.4, 0.8], min=1e-4, max=10.0,
                                  help="ball radius per level (normalised units)")
    sa_nsamples: list[int] = param([32, 32, 32, 32], min=1, max=1024, help="neighbours per centre per level")
    sa_mlps: list[list[int]] = param([[32, 32, 64], [64, 64, 128], [128, 128, 256], [256, 256, 512]],
                                     help="shared MLP widths per set-abstraction level")
    fp_mlps: list[list[int]] = param([[128, 128, 128], [256, 128], [256, 256], [256, 256]],
                                     help="feature-propagation MLP widths; fp_mlps[0] ends on the input points")
    head_hidden: int = param(256, min=1, max=4096, help="hidden width of the per-point output head")
    norm: str = param("layer", choices=("layer", "batch", "none"), help="normalisation layer of the MLPs")
    normalize_input: bool = param(True, help="centre each cloud and scale its farthest point to target_radius")
    target_radius: float = param(0.5, min=1e-3, max=100.0,
                                 help="radius of a normalised cloud (0.5: the radii assume clouds ~1 m across)")


@dataclass(frozen=True)
class EncoderOptimParams:
    """AdamW with linear warm-up and a cosine schedule (``encoder.optim``)."""

    lr: float = param(1e-3, min=1e-7, max=1.0, help="AdamW peak learning rate")
    weight_decay: float = param(1e-2, min=0.0, max=1.0, help="AdamW decoupled weight decay")
    warmup_steps: int = param(0, min=0, max=1_000_000, help="linear warm-up steps before the cosine")
    min_lr_ratio: float = param(0.01, min=0.0, max=1.0, help="final lr / peak lr of the cosine")


@dataclass(frozen=True)
class EncoderParams(DataParallelParams):
    """Correspondence encoder training, reference observation and report (``train_encoder`` stage).

    Reads the track store at ``track.out_dir`` and the pair list at ``pairs.out_dir``.
    """

    model: EncoderModelParams = field(default_factory=EncoderModelParams)
    loss: InfoNCEConfig = field(default_factory=lambda: InfoNCEConfig(symmetric=True))
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    optim: EncoderOptimParams = field(default_factory=EncoderOptimParams)
    batch_size: int = param(4, min=1, max=4096, help="pairs per batch")
    max_epochs: int = param(8, min=1, max=100_000,
                            help="training epochs (early stopping may end sooner); 8 fits the default scale on 2 CPU "
                                 "cores, the paper scale trains 200 on a GPU")
    max_train_pairs: int = param(0, min=0, help="use at most this many training pairs (0 = all; seeded subset)")
    early_stopping_patience: int = param(5, min=1, max=10_000,
                                         help="epochs without a lower validation identification error before stopping")
    val_videos_per_deformation: int = param(1, min=0, max=1000,
                                            help="videos of each deformation held out for validation and the report "
                                                 "(split by video; a deformation keeps >= 1 training video)")
    exclude_deformations: list[str] = param([], choices=("VC", "HC", "DC", "TF", "IF"),
                                            help="deformations left out of training (ablation w/o TF/IF; "
                                                 "pairs.exclude_deformations also applies); still reported")
    reference_video: str = param("", help="video id of the reference observation; empty = the first training "
                                          "video (by id) of reference_deformation")
    reference_deformation: str = param("VC", choices=("VC", "HC", "DC", "TF", "IF"),
                                       help="deformation of the default reference video")
    reference_frame: int = param(-1, min=-1,
                                 help="frame of the reference video; -1 = the first frame with all 10 keypoints labelled")
    similarity_threshold: float = param(0.5, min=-1.0, max=1.0,
                                        help="identified keypoints with a lower feature similarity (cosine) are "
                                             "unreliable: reported by the encoder report, the demos stage, the "
                                             "evaluation and the runtime, ringed on the annotation page")
    report_frames_per_video: int = param(5, min=1, max=100_000,
                                         help="evenly spaced valid frames of each held-out video in the report")
    id_thresholds_cm: list[float] = param([2.0, 5.0], min=0.0, max=1000.0,
                                          help="identification error thresholds reported as shares (cm)")
    novel_tracks_dir: str = param("", help="optional track store of novel bags (e.g. bag08-10) to report on; "
                                           "empty = none")
    threads: int = param(0, min=0, max=1024, help="torch CPU threads; 0 = all cores")
    progress_every_s: float = param(60.0, min=0.0, max=86400.0,
                                    help="log a line with step, rate and ETA this often while training (s); 0 = none")
    accelerator: str = param("cpu", choices=("cpu", "gpu", "auto"), help="Lightning accelerator")
    out_dir: str = param("models/encoder", help="encoder.safetensors, config.json, reference.npz")
    checkpoint_dir: str = param("data/encoder_checkpoints",
                                help="Lightning checkpoints (an interrupted run resumes from last.ckpt)")
    report: str = param("reports/encoder.json", help="per-deformation report and training history")
    figures_dir: str = param("reports/figures", help="encoder_feature_field.png, encoder_identification.png")
    metrics: str = param("reports/metrics/encoder.json", help="DVC metrics: identification per deformation")

    def __post_init__(self) -> None:
        if self.model.n_points < max(self.model.sa_npoints):
            raise ValueError(f"encoder.model.n_points={self.model.n_points} is below the largest sa_npoints "
                             f"{max(self.model.sa_npoints)}")


@dataclass(frozen=True)
class PairsParams:
    """Frame pairs for the correspondence encoder (``pairs`` stage); reads the store at ``track.out_dir``."""

    p_m: float = param(0.004, min=1e-12, max=1.0,
                       help="keep probability of each pair of valid frames (paper: 0.001 on 120 videos of up to "
                            "46 frames; 0.004 at the default scale of 30 videos of 20 frames: 441 training pairs, "
                            "held-out error 3.0 cm against 4.5 at 0.001; `dexknot encoder-scaling`)")
    exclude_deformations: list[str] = param([], choices=DEFORMATION_LABELS,
                                            help="videos of these deformations are left out (ablation w/o TF/IF)")
    min_valid_keypoints: int = param(6, min=0, max=10,
                                     help="a track-valid frame also needs this many labelled keypoints")
    out_dir: str = param("data/pairs", help="pairs.npz (see dexknot.correspondence.pairs_stage)")
    metrics: str = param("reports/metrics/pairs.json", help="DVC metrics: pair count and mix")



@dataclass(frozen=True)
class EncoderScalingParams:
    """The encoder's data-scaling curve (``dexknot encoder-scaling``, no stage: about 20 min on 2 cores).

    Trains the ``train_encoder`` stage's encoder once per pair-sampling rate, on pairs drawn from the
    same track store, and measures each on the stage's held-out videos and on the robot's first frames.
    """

    p_m: list[float] = param([0.001, 0.004, 0.016], min=1e-12, max=1.0,
                             help="pair keep probabilities, one trained encoder each (pairs.p_m is the default "
                                  "run's; the training pairs grow in proportion)")
    demos_dir: str = param("data/raw/demos", help="robot episodes with /ground_truth/keypoints_3d: each encoder "
                                                  "identifies their first frames as the demos stage does; '' = none")
    along_episodes: int = param(8, min=0, max=100000,
                                help="of these episodes, this many evenly chosen are also followed along their "
                                     "length with demos.keypoint_source and demos.guard (the demos stage's error)")
    work_dir: str = param("data/encoder_scaling", help="one folder per rate: pairs, encoder bundle, checkpoints")
    metrics: str = param("reports/metrics/encoder_scaling.json", help="held-out and robot-scene error per rate")
    figure: str = param("reports/figures/encoder_scaling.png", help="the curve: error against training pairs")
