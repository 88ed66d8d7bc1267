# DexKnot pipeline parameters: the single source of truth for every knob.
# Schema, ranges and help texts: src/dexknot/config.py (`dexknot params show --help-fields`).
# Change a value for one experiment with `dvc exp run -S section.key=value`.

seed: 0

tracking:
  experiment: dexknot

synth:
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
  max_retries: 3
  workers: 0
  out_dir: data/raw
  figures_dir: reports/figures
  metrics: reports/metrics/synth.json
  physics:
    timestep: 0.002
    n_segments: 24
    contact_margin: 0.005
    rim_clearance: 0.006
    settle_time: 0.4
    poisson: 0.3
    bag_joint: fixed
    max_velocity: 50.0
    edge_timeconst: 0.004
    taut_slack: 0.03
    grasp_timeconst: 0.01
    friction: 0.8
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
      lean_deg: [20.0, 35.0]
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
  demos:
    enabled: true
    bag_set: demonstration
    bags: []
    deformations: [VC, HC]
    episodes_per_bag_deformation: 9
    max_attempts_per_bag_deformation: 27
    probe_deformations: [DC, TF, IF]
    probe_episodes: 2
    steps: 160
    fps: 10.0
    render: true
    abort_stretch: 0.25
    metrics: reports/metrics/expert.json
    figure: reports/figures/expert_episode.gif
    expert:
      right_grasp_fraction: 0.6
      present_height: 0.7
      eye_inset: 0.03
      eye_height: 0.04
      eye_depth: 0.05
      approach: [-0.04, 0.0, 0.04]
      hook_offset: 0.012
      pull_left: [-0.02, -0.1, 0.06]
      pull_right: [0.01, 0.0, 0.01]
      randomisation: 0.006
      timing_jitter: 0.02
      t_grasp: 0.2
      t_present: 0.32
      t_thread: 0.48
      t_hook: 0.6
      t_regrasp: 0.76
      t_pull: 0.95
      close_fraction: 0.03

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
  rgb: [0.7, 0.72, 0.75]
  hand_rgb: [0.25, 0.25, 0.28]


knot:
  mode: geometric
  hold_steps: 3
  link_threshold: 0.5
  rim_closure_depth: 0.05
  inner_fraction: 0.5
  hook_tolerance: 0.025
  separation: 0.15
  max_stretch: 0.15
  crossing_height: 0.12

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
