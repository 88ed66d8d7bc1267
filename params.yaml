# DexKnot pipeline parameters: the single source of truth for every knob (the code defaults equal
# these values, tests/config/test_defaults.py). Schema, units and reasons: src/dexknot/config/
# (`dexknot params show --help-fields`). One experiment: `dvc exp run -S section.key=value`.

seed: 0
# Policies the pipeline trains, one stage train_policy@<method> each (the ablations train dexknot only).
trained_methods: [dexknot, dp3, dp]

mlflow:
  experiment: dexknot
  system_metrics_interval_s: 10.0   # training stages' system/* metrics (CPU, memory, GPU)

synth:
  enabled: true           # false when a lab brings its own recordings (ingest.recordings_dir)
  catalog: configs/bags.yaml
  bag_set: correspondence
  bags: []
  deformations: [VC, HC, DC, TF, IF]
  videos_per_bag_deformation: 1
  frames_per_video: 20
  fps: 10.0
  width: 640
  height: 480
  markers: true
  marker_radius_scale: 1.6
  handle_bands: 12
  annotation_noise_px: 0.0
  max_handle_stretch: 0.05
  max_retries: 20
  workers: 0
  out_dir: data/raw
  figures_dir: reports/figures
  metrics: reports/metrics/synth.json
  physics:
    timestep: 0.002
    n_segments: 24
    contact_margin: 0.005
    rim_clearance: 0.006
    settle_time: 1.6
    poisson: 0.3
    bag_joint: fixed
    abort_stretch: 0.25      # a robot episode whose handle stretches past this ends as unstable
    max_velocity: 50.0
    edge_timeconst: 0.004
    taut_slack: 0.03
    grasp_timeconst: 0.01
    friction: 0.8
  start:                 # every start state is untied and at rest, else redrawn (dexknot.sim.knot_tug)
    max_penetration: 0.002
    max_speed: 0.1
    max_resamples: 50
  world:
    table_height: 0.75
    table_center: [0.6, 0.0]
    table_half_size: [0.4, 0.6]
    table_rgb: [0.55, 0.45, 0.35]
    bag_position: [0.6, 0.0]
    bag_position_jitter: 0.03
    bag_yaw_jitter_deg: 10.0
    camera_position: [0.1, 0.0, 1.5]
    camera_lookat: [0.62, 0.0, 0.9]
    fx: 615.0
    fy: 615.0
    znear: 0.05
    zfar: 4.0
    visibility_tolerance: 0.012
  depth_noise:
    enabled: true
    baseline: 0.05
    disparity_noise_px: 0.08
    subpixel_step_px: 0.125
    edge_threshold: 0.03
    edge_dropout: 0.6
    edge_width_px: 2
    missing_rate: 0.003
    min_range: 0.28
    max_range: 6.0
  hand:
    render: true
    amplitude: 0.035
    min_frequency: 0.15
    max_frequency: 0.6
    n_components: 3
    ramp_time: 0.5
    grasp_fraction: [0.35, 0.65]
    skin_rgb: [0.85, 0.66, 0.55]
  deformation:
    VC:
      section: rope
      tilt_deg: [-10.0, 10.0]
      lean_deg: [-8.0, 8.0]
      twist_deg: [-10.0, 10.0]
      bulge_rad: [0.2, 0.5]
      pair_jitter_deg: 5.0
      lean_same_side: false
    HC:
      section: rope
      tilt_deg: [65.0, 80.0]
      lean_deg: [-8.0, 8.0]
      twist_deg: [-10.0, 10.0]
      bulge_rad: [0.2, 0.5]
      pair_jitter_deg: 5.0
      lean_same_side: false
    DC:
      section: rope
      tilt_deg: [35.0, 50.0]
      lean_deg: [-8.0, 8.0]
      twist_deg: [-10.0, 10.0]
      bulge_rad: [0.2, 0.5]
      pair_jitter_deg: 5.0
      lean_same_side: false
    TF:
      section: ribbon
      tilt_deg: [-60.0, -40.0]
      lean_deg: [5.0, 15.0]        # 20-35 deg made the two arches overlap: 13 of 40 starts linked, 14 more through an eye or interpenetrating
      twist_deg: [50.0, 90.0]
      bulge_rad: [0.2, 0.5]
      pair_jitter_deg: 5.0
      lean_same_side: false
    IF:
      section: ribbon
      tilt_deg: [-55.0, -35.0]
      lean_deg: [30.0, 50.0]
      twist_deg: [-10.0, 10.0]
      bulge_rad: [0.2, 0.5]
      pair_jitter_deg: 5.0
      lean_same_side: true

# The scripted expert (stage `expert`): demonstrations in the world of `synth` (its bags, physics,
# camera). Off (enabled: false) when a lab brings its own demonstrations (demos.demos_dir).
expert:
  enabled: true
  bag_set: demonstration
  bags: []
  deformations: [VC, HC]
  episodes_per_bag_deformation: 9
  keep: knot           # only episodes whose knot held the tug (the clasp: 17 of 36 VC/HC probes); stable = every stable one
  max_attempts_per_bag_deformation: 27
  probe_deformations: [DC, TF, IF]
  probe_episodes: 2
  steps: 206           # knot step (first of the held tugs that last) p95 158 of 16 clasp knots x 1.3; the plan takes script.plan_steps
  length_margin: 0.3
  render: true
  workers: 0
  ray_address: ""       # "" = local processes; local = a Ray cluster for this run; auto / HOST:PORT = a running cluster
  out_dir: data/raw/demos
  summary: data/raw/demos_summary.json
  metrics: reports/metrics/expert.json
  figure: reports/figures/expert_episode.gif
  script:
    plan_steps: 160             # the phases t_* are fractions of it; the hands hold after it
    right_grasp_fraction: 0.7
    present_height: 0.7
    eye_position: 0.8
    eye_depth: 0.05
    approach: [-0.04, 0.0, 0.04]
    hook_fraction: 0.92
    hook_offset: 0.012
    hook_min_height: 0.03   # 0 dragged the held bight under the left inner pin in most VC/HC starts (a rope passage)
    left_grasp_fraction: 0.2
    pull_stretch_limit: 0.1
    pull_left: [-0.02, -0.1, 0.0]
    pull_right: [0.01, 0.0, -0.01]
    randomisation: 0.006
    timing_jitter: 0.02
    t_grasp: 0.2
    t_present: 0.32
    t_thread: 0.48
    t_hook: 0.6
    t_regrasp: 0.76
    t_pull: 0.95
    close_fraction: 0.03
    plan: clasp                 # ties knots that hold the tug in 17/36 VC/HC probes; thread_hook ties none (docs/knot_check.md)
    clasp_grasp_fraction: 0.6
    clasp_lean: 0.12
    clasp_lower: 0.05
    clasp_over_fraction: 0.6
    clasp_over_height: 0.03
    clasp_offset: 0.03
    clasp_rest_level: 0.45      # half handles above the pins; the old 1 cm above the over point left the bight at ~0.23: 8/18 held, 9/18 at 0.45 (no pull-back)
    clasp_pull_back: 0.0        # 0.06 (and 3 cm up) pulled the bight back out of the left eye: 2/18 held vs 8/18 with none (docs/knot_check.md)
    clasp_pull_up: 0.0          # 0.03 alone (probed with a first lift): 3/18 held vs 8/18 with neither
    t_clasp_lower: 0.55
    t_clasp_up: 0.63
    t_clasp_over: 0.71
    t_clasp_down: 0.79
    t_clasp_pull: 0.9

robot:
  mount_position: [0.05, 0.2, 1.0]
  mount_rpy_deg: [0.0, 90.0, 0.0]
  home_posture: [0.989, -2.255, 1.895, 1.866, 2.719, -1.857, 1.083]
  arm_kp: 600.0
  arm_damping: 40.0
  arm_armature: 0.1
  hand_kp: 2.0
  hand_damping: 0.05
  hand_armature: 0.002
  finger_contact_timeconst: 0.02
  distal_coupling: 0.8
  control_rate: 10.0
  link_radius: 0.035
  grasp_radius: 0.03
  grasp_close: 0.6
  grasp_open: 0.3
  grasp_timeconst: 0.005
  grasp_torquescale: 0.0
  ik_damping: 0.02
  ik_max_iterations: 60
  ik_tolerance: 0.0005
  ik_rotation_tolerance: 0.01
  ik_rotation_weight: 0.05
  ik_posture_gain: 0.1
  ik_max_step: 0.3
  ik_restart_error: 0.01
  rgb: [0.7, 0.72, 0.75]
  hand_rgb: [0.25, 0.25, 0.28]

knot:
  # Success = the knot holds under a tug on a copy of the state (dexknot.config.KnotParams); S1-S3 are diagnostics.
  hold_steps: 3
  link_threshold: 0.5
  rim_closure_depth: 0.05
  passage_tolerance: 0.002
  inner_fraction: 0.5
  hook_tolerance: 0.03
  separation: 0.15
  max_stretch: 0.15
  crossing_substeps: 8
  tug_force: 0.5
  tug_seconds: 1.0
  tug_elevation_deg: 45.0
  tug_fraction: 0.5
  tug_pin_exclusion: 0.125
  tug_contact_distance: 0.05
  tug_confirm_force: 0.2
  tug_confirm_seconds: 3.0
  tug_every: 10          # periodic tugs locate the knot step (1 s resolution); each costs 0.15-0.35 s of CPU
  tug_from: S1           # S1 = tug from the threading on (the clasp holds its own handles: S2/S3 never come); S3 = thread_hook's hooks

check_knots:             # the knot check's labelled validation suite (dexknot.evaluation.knot_validation)
  families: [still, random, threaded_released, threaded_pulled_back, hooks_without_threading, own_handle_holds, constructed_unwrapped, expert, constructed]
  bag_set: demonstration
  deformations: [VC, HC, DC, TF, IF]
  negatives_per_deformation: 14
  random_per_deformation: 10
  random_hold_steps: 5
  steps: 100
  positive_deformations: [VC, HC]
  positives_per_deformation: 15
  constructed_deformations: [VC, HC, DC, TF, IF]
  constructed_per_deformation: 6      # two per demonstration bag; an episode takes 2-3 s (60 cases with the control: about 3 min)
  constructed:                        # ideal hands tie the handles (dexknot.evaluation.constructed_knot); see docs/knot_check.md
    construction: clasp               # measured (docs/knot_check.md): clasp 10 of 30 suite cases held, twist 0 of 15, wrap 0 of 12
    finger_fractions: [0.4, 0.6]      # twist / wrap: two fingers either side of the apex; clasp: clasp_*_finger
    bar_length: 0.06
    kp: 40.0                          # clasp held 7 of 12 exploration starts at 40 N/m, 1.5 N (3 of 12 at 20 N/m, 1 N: the bight lagged 2-5 cm)
    kd: 0.2
    max_force: 1.5                    # 2-3 N caps made the twist drag a leg under the inner pin
    lift_height: 0.6                  # 0.85 stretches the handles 4-7 % before any twist
    twist_radius: 0.04
    twist_deg: 360.0
    twist_waypoints: 8
    pull_apart: 0.5
    pull_height: 0.5
    t_lift: 0.15
    t_twist: 0.6
    t_pull: 0.9
    release_steps: 20                 # 2 s without a force before the last tug: the clasp that held stays within 2 cm
    wrap_lean: 0.05
    wrap_at: 0.5
    wrap_radius: 0.03
    clasp_left_finger: 0.46           # the vertices the expert's clasp pinches weld (bag04 VC seed 0: 11 and 14 of 24)
    clasp_right_finger: 0.58
  label_pulls:            # verify a positive's label by 7 other pulls (docs/knot_check.md, "The positives' labels"): vouched cases held 0-1 or 4-7
    force_n: [0.5, 0.5, 1.0, 0.3, 0.5, 0.5, 0.5]
    seconds: [1.0, 1.0, 1.0, 3.0, 3.0, 1.0, 1.0]
    elevation_deg: [30.0, 60.0, 45.0, 45.0, 45.0, 45.0, 45.0]
    fraction: [0.5, 0.5, 0.5, 0.5, 0.5, 0.4, 0.6]
    quorum: 0.5           # a knot when more than half hold
  sheet_cases: 12
  workers: 0
  ray_address: ""       # "" = local processes; local = a Ray cluster for this run; auto / HOST:PORT = a running cluster
  report: reports/knot_check.json
  metrics: reports/metrics/knot_check.json
  figure: reports/figures/knot_check.png

# Bag point clouds, written once: track.cloud, demos.identify_cloud and demos.policy_cloud hold only
# what differs from this block (dexknot.config.CLOUD_USES).
cloud:
  n_points: 4096
  workspace_min: [0.15, -0.6, 0.755]   # 5 mm above the table top: a robot scene has no bag mask, the box cuts the table away
  workspace_max: [1.05, 0.6, 1.5]
  max_points_before_filter: 8192
  outlier_method: image
  outlier_neighbors: 16
  outlier_window_radius: 1
  outlier_std_ratio: 2.0
  fps_bucket_height: 7
  min_points: 512

ingest:
  recordings_dir: data/raw/recordings
  out_dir: data/ingested
  on_error: fail
  workers: 0
  frames_per_chunk: 1
  compression_level: 3
  max_rotation_error: 0.001
  report: reports/ingest.json
  metrics: reports/metrics/ingest.json

track:
  min_valid_keypoints: 6
  cloud_colour: false
  max_unusable_video_share: 0.2
  workers: 0
  compression_level: 3
  out_dir: data/tracks
  report: reports/track.json
  metrics: reports/metrics/tracking.json
  figures_dir: reports/figures
  segmentation:
    first_frame: classical
    propagation: classical
    device: cpu
    sam_checkpoint: ''
    sam_model_type: vit_b
    sam2_checkpoint: ''
    sam2_config: configs/sam2.1/sam2.1_hiera_s.yaml
    cutie_checkpoint: ''
    cutie_max_internal_size: 480
    classical:
      max_depth_m: 2.0
      plane_distance_m: 0.005
      plane_ransac_iterations: 200
      plane_sample_points: 5000
      plane_refit_every: 10
      min_height_m: 0.01
      colour_bins: [8, 16, 16]
      colour_smoothing_bins: 1.0
      colour_prior: 0.0001
      grabcut_iterations: 3
      seed_radius_px: 6
      colour_threshold: 0.5
      morph_radius_px: 0
      box_min_inside_fraction: 0.6
      propagate_margin_px: 15
      min_area_px: 200
      seed: 0
  tracker:
    backend: lk
    device: cpu
    lk:
      colour: true
      win_size: 15
      max_level: 3
      max_iterations: 30
      epsilon: 0.01
      fb_threshold_px: 1.0
      patch_radius: 7
      reanchor_radius: 3
      reanchor_ncc: 0.8
      visible_ncc: 0.4
      confident_ncc: 0.6
      recovery_radius: 24
      recovery_ncc: 0.7
      depth_jump_m: 0.03
      depth_window_radius: 2
      depth_min_valid: 3
      mask_margin_px: 3
    tapir:
      checkpoint: ''
      resolution: [256, 256]
      visibility_threshold: 0.5
      query_chunk_size: 64
    cotracker:
      checkpoint: ''
      window_len: 16
  cloud:                            # what differs from `cloud`
    workspace_min: [0.15, -0.6, 0.74]   # the bag mask cuts the table away: the box keeps the bag's lowest points
  keypoints:
    depth_window_radius: 2
    depth_min_valid: 3
    max_attach_distance_m: 0.015

pairs:
  p_m: 0.004              # the paper's 0.001 on 30 short videos: 114 pairs; 441 cut the held-out error 4.5 -> 3.0 cm
  exclude_deformations: []
  min_valid_keypoints: 6
  out_dir: data/pairs
  metrics: reports/metrics/pairs.json

# Correspondence encoder (stage `train_encoder`). Default scale for 2 CPU cores: 1024-point clouds,
# 8 epochs; the model keeps the paper's d = 512 and m = 150. Paper scale (GPU): README, "Paper scale".
encoder:
  model:
    feature_dim: 512
    n_points: 1024
    use_color: false
    sa_npoints: [256, 64, 16, 4]
    sa_radii: [0.1, 0.2, 0.4, 0.8]
    sa_nsamples: [32, 32, 32, 32]
    sa_mlps: [[32, 32, 64], [64, 64, 128], [128, 128, 256], [256, 256, 512]]
    fp_mlps: [[128, 128, 128], [256, 128], [256, 256], [256, 256]]
    head_hidden: 256
    norm: layer
    normalize_input: true
    target_radius: 0.5
  loss:
    n_negatives: 150
    temperature: 0.1
    exclusion_radius: 0.01
    symmetric: true
  augmentation:
    enabled: true
    max_rotation_deg: 20.0       # beyond the bag yaw jitter, well below 90: a half turn swaps the handles
    scale_min: 0.85
    scale_max: 1.15
    jitter_std: 0.002
    jitter_clip: 0.005
    max_dropout: 0.2
  optim:
    lr: 0.001
    weight_decay: 0.01
    warmup_steps: 0
    min_lr_ratio: 0.01
  batch_size: 4
  max_epochs: 8
  max_train_pairs: 0
  early_stopping_patience: 5
  val_videos_per_deformation: 1
  exclude_deformations: []
  reference_video: ''
  reference_deformation: VC
  reference_frame: -1
  similarity_threshold: 0.5
  report_frames_per_video: 5
  id_thresholds_cm: [2.0, 5.0]
  novel_tracks_dir: ''
  threads: 0
  progress_every_s: 60   # a log line with step, rate and ETA while training
  accelerator: cpu
  devices: 1
  num_nodes: 1
  strategy: auto         # ddp with devices > 1: data-parallel (docs/scaling.md)
  out_dir: models/encoder
  checkpoint_dir: data/encoder_checkpoints
  report: reports/encoder.json
  figures_dir: reports/figures
  metrics: reports/metrics/encoder.json

# The encoder's data-scaling curve (`dexknot encoder-scaling`, no stage; docs/results.md): one encoder per
# pair rate on the same videos, held-out error and the robot's first frames (and 8 episodes along).
encoder_scaling:
  p_m: [0.001, 0.004, 0.016]
  demos_dir: data/raw/demos
  along_episodes: 8
  work_dir: data/encoder_scaling
  metrics: reports/metrics/encoder_scaling.json
  figure: reports/figures/encoder_scaling.png

# Demonstration preprocessing (stage `demos`). Tracking and 3-D lifting use track.tracker and
# track.keypoints, as the correspondence videos and the robot at run time; weak identifications,
# encoder.similarity_threshold.
demos:
  demos_dir: data/raw/demos
  encoder_checkpoint: models/encoder/encoder.safetensors
  reference: models/encoder/reference.npz
  keypoint_source: track          # track | reidentify (w/o TAP ablation) | ground_truth (oracle, diagnosis only)
  identify_cloud: {}                 # as `cloud`; point count, FPS, outliers must be the encoder bundle's training cloud (its box is the scene's)
  robot_self_filter_margin_m: 0.02   # arms and hands out of the identification cloud (the encoder saw bags only)
  robot_self_filter_stride_px: 3     # the robot model tests every 3rd pixel: 11 instead of 55 ms a frame
  guard:                             # tracked keypoints checked every step; lost ones re-identified
    enabled: true                    # stale keypoints 58 -> 18 %, error 15.2 -> 10.0 cm along the demos (docs/results.md)
    max_step_m: 0.02                 # from where the hands carried it (5 cm before the hand motion prior)
    neighbour_stretch: 0.5
    local_radius_m: 0.05
    reidentify_every: 3
    occlusion_step_m: 0.01           # behind the arms or hands (robot model): hidden, not valid (valid when hidden 72 -> 30 %)
    occlusion_skip_m: 0.02
    hand_motion_sigma_m: 0.08        # keypoints move with the closed hand that holds them (dexknot.perception.hand_motion)
  identify_min_component_px: 100     # depth speckle on the table top out of it too
  policy_cloud:                      # DP3's observation: a workspace crop of 1024 points (as in the DP3 paper)
    n_points: 1024
    min_points: 256
  image_size: [96, 128]
  val_fraction: 0.1
  normalizer_eps: 0.0001
  skip_failed: false     # expert.keep: knot keeps only episodes whose knot held; a lab's failed demos can be dropped here
  limit_tolerance: 0.001
  error_thresholds_m: [0.02, 0.05]
  visibility_tolerance_m: 0.015      # a true keypoint is seen when depth at its pixel agrees this well (error reported seen vs hidden)
  workers: 0
  compression_level: 3
  chunk_steps: 64
  out_dir: data/demos
  report: reports/demos.json
  figures_dir: reports/figures
  metrics: reports/metrics/demos.json

# Policy training (stages `train_policy@<method>`, one per trained_methods): same network and loop for
# the three methods, which differ only in the observation encoder.
policy:
  network:
    d_model: 256
    horizon: 16
    n_obs_steps: 1
    n_action_steps: 8
    n_layers: 6
    n_heads: 4
    mlp_ratio: 4.0
    dropout: 0.1
    attn_dropout: 0.1
    unet_down_dims: [256, 512, 1024]
    image_base_width: 64
    image_crop_fraction: 0.9   # DP's random crop in training, centre crop at inference
    num_train_timesteps: 100
    num_inference_steps: 10
  train:
    epochs: 4
    batch_size: 32
    lr: 0.0003
    weight_decay: 1.0e-06
    warmup_steps: 50
    ema: true
    ema_power: 0.75
    ema_max_decay: 0.9999
    val_every_n_epochs: 1
    val_num_inference_steps: 10
    max_val_batches: 4
    plot_windows: 4
    accelerator: auto
    devices: 1
    num_nodes: 1
    strategy: auto       # ddp with devices > 1: data-parallel (docs/scaling.md)
    bf16: false
    compile: false
    num_workers: 0
    torch_threads: 0
    resume: true
    progress_every_s: 60    # a log line with step, rate and ETA (a log file shows the bar as nothing)
    checkpoint_dir: models/policy_checkpoints
    snapshot_every_n_epochs: 1   # EMA snapshots for the closed-loop learning curve (stage learning_curve)
  control:
    plan_ahead_steps: 2   # a step never waits for a plan: 1 robot p99 21 ms, 112 ms at 0 (bench/bench_runtime.py)
  obs:
    keypoint_validity: true   # keypoints (n_obs, 10, 3) + a 0/1 validity channel: the DexKnot policy sees stale keypoints
  # prediction_type: what the head regresses. sample (the clean chunk) is DP3's and, by measurement,
  # DexKnot's (docs/results.md, 'Sample prediction'); epsilon (the noise) is Diffusion Policy's.
  dexknot: {obs_type: keypoints, head: dit, prediction_type: sample}
  dp3: {obs_type: pointcloud, head: dit, prediction_type: sample}
  dp: {obs_type: image, head: dit, prediction_type: epsilon}
  out_dir: models/policy
  snapshot_dir: models/policy_snapshots
  metrics_dir: reports/metrics
  figures_dir: reports/figures

# First-frame annotation of real recordings (`dexknot annotate`, no stage).
annotate:
  encoder: ""
  move_threshold_px: 5.0
  device: cpu
  metrics: reports/metrics/annotate.json

# Closed-loop evaluation in the simulated world (stage `evaluate`). Default scale: the first
# bag of each set, VC (a demonstration state) and the two flattened states TF and IF, 1 trial
# (30 trials of the 5 methods, about 5 minutes on 2 CPU cores); paper scale: bags_per_set: 0
# (3 seen + 3 unseen bags), all five states and trials: 3 (docs/decisions.md, "Evaluation").
# A trained policy runs its own DDIM steps and the runtime's safety filter (deploy.safety).
evaluate:
  methods: [dexknot, dp3, dp, oracle, random]   # oracle (the expert) and random: reference rows
  catalog: configs/bags.yaml
  seen_set: demonstration
  unseen_set: evaluation
  bags_per_set: 1
  deformations: [VC, TF, IF]
  trials: 1
  steps: 206
  keypoint_source: track
  policy_dir: models/policy
  temporal_ensemble: false
  workers: 0
  ray_address: ""       # "" = local processes; local = a Ray cluster for this run; auto / HOST:PORT = a running cluster
  rollout_size: [120, 160]
  rollout_stride: 4
  report: reports/eval.json
  tables_dir: reports/tables
  plots_dir: reports/plots
  figures_dir: reports/figures
  metrics: reports/metrics/eval.json

# Deploy (stage `deploy`): bundle the chosen policy and the encoder, push to the target, register
# in MLflow (alias `production`). Tokens are never params.
# Closed-loop learning curve (stage `learning_curve`, issue 18): the evaluation's trials on every
# EMA snapshot of train_policy (policy.train.snapshot_every_n_epochs), seen bags, demonstrated states.
learning_curve:
  methods: [dexknot]
  bags_per_set: 0        # all 3 seen bags: on bag04 alone the expert knotted 0 of 6 (its weakest bag)
  deformations: [VC, HC]
  trials: 2              # 12 trials per snapshot; issue 18 asks 20 per cell for a reading (docs/results.md)
  workers: 0
  metrics: reports/metrics/learning_curve.json
  figure: reports/figures/policy_learning_curve.png

# Success against the number of demonstrations (`dexknot data-scaling`, no stage: hours at this scale;
# docs/results.md): one expert run at the largest level, the levels nested in it; each level through the
# demos and train_policy code, scored on the learning curve's trials (set its `trials` to 20 for a reading).
data_scaling:
  method: dexknot
  episodes_per_cell: [9, 25, 50]   # 3 seen bags x VC/HC: up to 54 (the paper), 150, 300 demonstrations
  attempts_per_episode: 3.0        # expert's 27 attempts for 9 kept
  equal_steps: false               # true: fewer epochs for more data (the smallest level's step count)
  workers: 0
  work_dir: data/data_scaling
  metrics: reports/metrics/data_scaling.json
  table: reports/tables/data_scaling.md
  figure: reports/figures/data_scaling.png

deploy:
  method: dexknot
  policy_dir: models/policy
  encoder_dir: models/encoder
  bundle_dir: models/bundle
  target: models/deployed
  runtime_url: ''
  registered_model: dexknot-policy
  alias: production
  keep_releases: 3
  timeout_s: 120.0
  safety:
    max_joint_step: 0.4            # above 99.97 % of the demonstrated |action - state| (0.05 stalled the policy)
    state_limit_tolerance: 0.05
    watchdog_s: 0.5
  server:
    host: 127.0.0.1
    port: 8000
    deploy_port: 8001
    inference_threads: 2
    torch_threads: 1
    max_sessions: 16
    max_pending_starts: 4
    max_message_bytes: 16777216
    max_upload_bytes: 2147483648
    token_env: DEXKNOT_DEPLOY_TOKEN
    token_file_env: DEXKNOT_DEPLOY_TOKEN_FILE
  report: reports/deploy.json
  metrics: reports/metrics/deploy.json

# Robot client example (`dexknot robot-client --sim`, no stage): one simulated episode through a running
# `dexknot serve` (port deploy.server.port, pace robot.control_rate); start state and policy seed of the
# evaluate trial (bag_id, deformation, trial).
robot_client:
  host: 127.0.0.1
  steps: 206
  bag_id: bag04
  deformation: VC
  trial: 0
  result: reports/robot_client.json
