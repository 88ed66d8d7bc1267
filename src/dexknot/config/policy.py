"""The knobs of demonstration preprocessing and policy training (params.yaml ``demos``, ``policy``).

Composed into the params.yaml schema by :mod:`dexknot.config`. This module imports
nothing heavy (no torch), so loading params stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dexknot.config.perception import CloudParams, KeypointGuardParams
from dexknot.config.schema import DataParallelParams, param

KEYPOINT_SOURCES = ("track", "reidentify", "ground_truth")
METHODS = ("dexknot", "dp3", "dp")
OBS_TYPES = ("keypoints", "pointcloud", "image")
HEADS = ("dit", "unet")
PREDICTION_TYPES = ("epsilon", "sample")


def _policy_cloud() -> CloudParams:
    # DP3: 1024 points after a workspace crop, no segmentation (as in the DP3 paper).
    return CloudParams(n_points=1024, min_points=256)


@dataclass(frozen=True)
class DemosParams:
    """Demonstration preprocessing (``demos`` stage): HDF5 episodes to the replay store.

    Tracking and 3-D lifting use ``track.tracker`` and ``track.keypoints``, the same
    settings as the correspondence videos and the robot at run time; keypoints identified
    below ``encoder.similarity_threshold`` are reported.
    """

    demos_dir: str = param("data/raw/demos", help="folder of demonstration episodes (*.hdf5); = expert.out_dir, "
                                                  "or a lab's own demonstrations (expert.enabled: false)")
    encoder_checkpoint: str = param("models/encoder/encoder.safetensors",
                                    help="trained correspondence encoder (safetensors in encoder.out_dir; a separate "
                                         "input so that an encoder trained elsewhere can be used)")
    reference: str = param("models/encoder/reference.npz",
                           help="annotated reference observation O_ref (.npz in encoder.out_dir, with the encoder)")
    keypoint_source: str = param("track", choices=KEYPOINT_SOURCES,
                                 help="track: identify on frame 0 then track (paper); reidentify: encoder every "
                                      "step (w/o TAP ablation); ground_truth: oracle, diagnosis only")
    # The encoder sees clouds as it was trained on: the point count, FPS and outlier settings must be
    # the bundle's training cloud record (track.cloud); the box crops the robot scene (no bag mask).
    identify_cloud: CloudParams = field(default_factory=CloudParams)
    policy_cloud: CloudParams = field(default_factory=_policy_cloud)
    robot_self_filter_margin_m: float = param(
        0.02, min=0.0, max=0.5, help="identification cloud: drop points this close to the robot model posed at the "
                                     "frame's joint state (m; covers depth noise); 0 = no self-filter")
    robot_self_filter_stride_px: int = param(
        3, min=1, max=16, help="self-filter: test every n-th pixel of each row and column against the robot model "
                               "and give the pixels between them their verdict (3: 11 instead of 55 ms a frame, "
                               "<= 5 robot pixels kept; docs/results.md); 1 = every pixel")
    guard: KeypointGuardParams = field(default_factory=KeypointGuardParams)
    identify_min_component_px: int = param(
        100, min=0, max=1000000, help="identification cloud: drop connected pixel areas smaller than this "
                                      "(depth speckle above the table); 0 = keep all")
    image_size: list[int] = param([96, 128], min=8, max=1024, help="RGB stored for DP: [height, width] px")
    val_fraction: float = param(0.1, min=0.0, max=0.9,
                                help="share of episodes held out for validation (at least one when > 0)")
    normalizer_eps: float = param(1e-4, min=1e-12, max=1.0,
                                  help="dimensions whose range is below this are only centred, not scaled")
    skip_failed: bool = param(False, help="leave out episodes whose success attribute is false (listed in the report); "
                                          "false by default: no scripted episode ties a knot yet (expert.keep)")
    limit_tolerance: float = param(1e-3, min=0.0, max=0.5,
                                   help="joint values this far beyond the limits are still accepted (rad)")
    error_thresholds_m: list[float] = param([0.02, 0.05], min=0.0, max=1.0,
                                            help="keypoint errors reported as shares within these (m)")
    visibility_tolerance_m: float = param(0.015, min=0.0, max=1.0,
                                          help="a true keypoint counts as seen by the camera when a depth return "
                                               "within the lifting window of its pixel lies this close to its depth "
                                               "(m; the error and the validity signal are reported for seen and "
                                               "hidden keypoints apart; synthetic episodes only)")
    workers: int = param(0, min=0, help="parallel processes; 0 = all cores")
    compression_level: int = param(3, min=1, max=22, help="zstd level of the replay store")
    chunk_steps: int = param(64, min=1, max=100000, help="steps per zarr chunk of the replay store")
    out_dir: str = param("data/demos", help="replay store (replay.zarr) and normalizer.json")
    report: str = param("reports/demos.json", help="per-episode report: keypoint error, warnings")
    figures_dir: str = param("reports/figures", help="demos_keypoint_error.png")
    metrics: str = param("reports/metrics/demos.json", help="DVC metrics file of the stage")

    def __post_init__(self) -> None:
        if len(self.image_size) != 2:
            raise ValueError(f"demos.image_size: expected [height, width], got {self.image_size}")


@dataclass(frozen=True)
class PolicyNetworkParams:
    """Network and diffusion sizes shared by the three methods (``policy.network``)."""

    d_model: int = param(256, min=8, max=4096, help="token width D (paper: 256)")
    horizon: int = param(16, min=1, max=256, help="actions per chunk H (paper: 16)")
    n_obs_steps: int = param(1, min=1, max=16, help="observation steps the policy sees (two tokens each)")
    n_action_steps: int = param(8, min=1, max=256, help="actions executed before re-planning (<= horizon)")
    n_layers: int = param(6, min=1, max=64, help="DiT blocks")
    n_heads: int = param(4, min=1, max=64, help="attention heads (divide d_model)")
    mlp_ratio: float = param(4.0, min=0.5, max=16.0, help="DiT MLP width / d_model")
    dropout: float = param(0.1, min=0.0, max=0.9, help="DiT residual dropout")
    attn_dropout: float = param(0.1, min=0.0, max=0.9, help="DiT attention dropout")
    unet_down_dims: list[int] = param([256, 512, 1024], min=8, max=4096, help="U-Net head channels per level")
    image_base_width: int = param(64, min=8, max=512, help="DP ResNet-18 stem width (64 = ResNet-18)")
    image_crop_fraction: float = param(0.9, min=0.05, max=1.0,
                                       help="DP's crop augmentation: each side cut to this fraction, at a random "
                                            "offset in training and centred at inference (Diffusion Policy's "
                                            "real-robot configs: 216x288 of 240x320 = 0.9; 1: no crop)")
    num_train_timesteps: int = param(100, min=1, max=10000, help="DDPM training steps (squared-cosine schedule)")
    num_inference_steps: int = param(10, min=1, max=10000,
                                     help="DDIM denoising steps per action chunk at inference: stored with the "
                                          "policy, run by the evaluation and by the robot runtime (10: about "
                                          "0.2 s per re-plan on one CPU core, docs/results.md)")

    def __post_init__(self) -> None:
        if self.n_action_steps > self.horizon or self.d_model % self.n_heads:
            raise ValueError(f"policy.network: need n_action_steps <= horizon and n_heads dividing d_model, got "
                             f"{self.n_action_steps}, {self.horizon}, {self.n_heads}, {self.d_model}")


@dataclass(frozen=True)
class PolicyTrainParams(DataParallelParams):
    """Optimisation, shared by the three methods so the comparison is fair (``policy.train``)."""

    epochs: int = param(4, min=1, max=100000,
                        help="training epochs (the default scale: 4 on the 54 default episodes, 912 gradient "
                             "steps, a CPU budget; raise it on a GPU)")
    batch_size: int = param(32, min=1, max=65536, help="windows per batch")
    lr: float = param(3e-4, min=1e-8, max=1.0, help="AdamW peak learning rate")
    weight_decay: float = param(1e-6, min=0.0, max=1.0, help="AdamW weight decay")
    warmup_steps: int = param(50, min=0, max=1000000, help="linear warm-up steps before the cosine decay")
    ema: bool = param(True, help="keep an EMA of the weights for validation and export")
    ema_power: float = param(0.75, min=0.01, max=10.0, help="EMA warm-up power (diffusion_policy: 0.75)")
    ema_max_decay: float = param(0.9999, min=0.0, max=1.0, help="largest EMA decay")
    val_every_n_epochs: int = param(1, min=1, max=100000, help="validation period (epochs)")
    val_num_inference_steps: int = param(10, min=1, max=10000,
                                         help="DDIM steps of the validation samples during training; separate from "
                                              "network.num_inference_steps so that validation can be made cheaper "
                                              "without changing the trained policy")
    max_val_batches: int = param(4, min=1, max=100000, help="validation batches per epoch (DDIM sampling is slow)")
    plot_windows: int = param(4, min=1, max=64, help="validation windows drawn in the sampled-trajectory plot")
    accelerator: str = param("auto", choices=("auto", "cpu", "gpu"), help="Lightning accelerator")
    bf16: bool = param(False, help="bf16 autocast (GPU)")
    compile: bool = param(False, help="torch.compile the action head (GPU)")
    num_workers: int = param(0, min=0, max=256, help="DataLoader worker processes")
    torch_threads: int = param(0, min=0, max=1024, help="intra-op CPU threads; 0 = torch default")
    resume: bool = param(True, help="resume an interrupted run of the same config from its last checkpoint")
    progress_every_s: float = param(60.0, min=0.0, max=86400.0,
                                    help="log a line with step, rate and ETA this often while training (s; a log "
                                         "file shows the progress bar as nothing until the end); 0 = none")
    checkpoint_dir: str = param("models/policy_checkpoints",
                                help="Lightning checkpoints per method (persistent, for resume)")
    snapshot_every_n_epochs: int = param(1, min=0, max=100000,
                                         help="export the EMA policy every this many epochs (and at the end) to "
                                              "policy.snapshot_dir/<method>/step_<optimiser step>/ for the "
                                              "closed-loop learning curve (stage learning_curve), for the methods "
                                              "of learning_curve.methods; 0 = none")


@dataclass(frozen=True)
class PolicyControlParams:
    """How the trained policy is run in closed loop, the same in the evaluation and the runtime (``policy.control``)."""

    plan_ahead_steps: int = param(2, min=0, max=255,
                                  help="plan each chunk on a thread from the observation this many steps before "
                                       "its boundary, so no control step waits for a plan (0: plan at the boundary, "
                                       "synchronously); < network.n_action_steps, + n_action_steps <= horizon; "
                                       "2: one robot's steps p99 21 ms against 112 ms at 0 (reports/bench/"
                                       "runtime.json); docs/architecture.md")


@dataclass(frozen=True)
class PolicyObsParams:
    """What the DexKnot policy observes besides the keypoint positions (``policy.obs``)."""

    keypoint_validity: bool = param(True,
                                    help="give the keypoint policy a per-keypoint validity channel (1 tracked, "
                                         "0 stale: the last value held), so its keypoint input is (n_obs, 10, 4); "
                                         "recorded in the policy's config.json and the bundle; docs/architecture.md")


@dataclass(frozen=True)
class PolicyMethodParams:
    """One method of the comparison: its observation encoder and action head."""

    obs_type: str = param("keypoints", choices=OBS_TYPES, help="keypoints (DexKnot), pointcloud (DP3), image (DP)")
    head: str = param("dit", choices=HEADS, help="action head: dit (diffusion transformer) or unet (1-D FiLM U-Net)")
    prediction_type: str = param("epsilon", choices=PREDICTION_TYPES,
                                 help="what the head regresses: the added noise (epsilon, Diffusion Policy's code) "
                                      "or the clean chunk (sample, DP3's code; DexKnot's by measurement, "
                                      "docs/results.md 'Sample prediction')")


@dataclass(frozen=True)
class PolicyParams:
    """Policy training (``train_policy@<method>`` stages), reading the replay store at ``demos.out_dir``."""

    network: PolicyNetworkParams = field(default_factory=PolicyNetworkParams)
    train: PolicyTrainParams = field(default_factory=PolicyTrainParams)
    control: PolicyControlParams = field(default_factory=PolicyControlParams)
    obs: PolicyObsParams = field(default_factory=PolicyObsParams)
    dexknot: PolicyMethodParams = field(default_factory=lambda: PolicyMethodParams("keypoints", "dit", "sample"))
    dp3: PolicyMethodParams = field(default_factory=lambda: PolicyMethodParams("pointcloud", "dit", "sample"))
    dp: PolicyMethodParams = field(default_factory=lambda: PolicyMethodParams("image", "dit"))
    out_dir: str = param("models/policy", help="one folder per method: EMA weights, normaliser, resolved config")
    snapshot_dir: str = param("models/policy_snapshots",
                              help="EMA policies along training, <method>/step_<k>/ (train.snapshot_every_n_epochs)")
    metrics_dir: str = param("reports/metrics", help="train_policy_<method>.json DVC metrics files")
    figures_dir: str = param("reports/figures", help="policy_<method>_samples.png sampled-trajectory plots")

    def __post_init__(self) -> None:
        ahead, network = self.control.plan_ahead_steps, self.network
        if ahead >= network.n_action_steps or ahead + network.n_action_steps > network.horizon:
            raise ValueError(f"policy.control.plan_ahead_steps: expected < network.n_action_steps "
                             f"({network.n_action_steps}) and + n_action_steps <= network.horizon "
                             f"({network.horizon}), got {ahead}")
