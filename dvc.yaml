# The DexKnot pipeline. Every knob is in params.yaml; each stage is a thin script
# in stages/ calling the library in src/dexknot/. Run with `make repro` (or
# `dvc repro` inside the activated .venv).
stages:
  synth:
    cmd: python stages/synth.py
    deps:
      - stages/synth.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/joints.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/io/recording.py
      - src/dexknot/pipeline.py
      - src/dexknot/sim/__init__.py
      - src/dexknot/sim/bag_model.py
      - src/dexknot/sim/camera.py
      - src/dexknot/sim/catalog.py
      - src/dexknot/sim/deformation.py
      - src/dexknot/sim/depth_noise.py
      - src/dexknot/sim/keypoints.py
      - src/dexknot/sim/knot_check.py
      - src/dexknot/sim/knot_tug.py
      - src/dexknot/sim/manual_video.py
      - src/dexknot/sim/preview.py
      - src/dexknot/sim/synth.py
      - ${synth.catalog}
    params:
      - seed
      - synth
      - knot
    outs:
      - ${synth.out_dir}/recordings
      - ${synth.out_dir}/synth_summary.json
      - ${synth.figures_dir}/synth_contact_sheet.png
      - ${synth.figures_dir}/synth_video.gif
    metrics:
      - ${synth.metrics}:
          cache: false
  expert:
    cmd: python stages/expert.py
    deps:
      - stages/expert.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/joints.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/io/recording.py
      - src/dexknot/pipeline.py
      - src/dexknot/robot
      - src/dexknot/sim/__init__.py
      - src/dexknot/sim/bag_model.py
      - src/dexknot/sim/camera.py
      - src/dexknot/sim/catalog.py
      - src/dexknot/sim/deformation.py
      - src/dexknot/sim/depth_noise.py
      - src/dexknot/sim/episode.py
      - src/dexknot/sim/expert.py
      - src/dexknot/sim/expert_demos.py
      - src/dexknot/sim/grasp.py
      - src/dexknot/sim/ik.py
      - src/dexknot/sim/keypoints.py
      - src/dexknot/sim/knot_check.py
      - src/dexknot/sim/knot_tug.py
      - src/dexknot/sim/manual_video.py
      - src/dexknot/sim/preview.py
      - src/dexknot/sim/robot_world.py
      - ${synth.catalog}
    params:
      - seed
      - expert
      - synth.catalog
      - synth.physics
      - synth.start
      - synth.world
      - synth.depth_noise
      - synth.deformation
      - synth.hand
      - synth.width
      - synth.height
      - robot
      - knot
    outs:
      - ${expert.out_dir}
      - ${expert.summary}
      - ${expert.figure}
    metrics:
      - ${expert.metrics}:
          cache: false
  check_knots:
    cmd: python stages/check_knots.py
    deps:
      - stages/check_knots.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/joints.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/evaluation/__init__.py
      - src/dexknot/evaluation/constructed_knot.py
      - src/dexknot/evaluation/knot_validation.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/io/recording.py
      - src/dexknot/pipeline.py
      - src/dexknot/robot
      - src/dexknot/sim/__init__.py
      - src/dexknot/sim/bag_model.py
      - src/dexknot/sim/camera.py
      - src/dexknot/sim/catalog.py
      - src/dexknot/sim/deformation.py
      - src/dexknot/sim/depth_noise.py
      - src/dexknot/sim/episode.py
      - src/dexknot/sim/expert.py
      - src/dexknot/sim/grasp.py
      - src/dexknot/sim/ik.py
      - src/dexknot/sim/keypoints.py
      - src/dexknot/sim/knot_check.py
      - src/dexknot/sim/knot_tug.py
      - src/dexknot/sim/manual_video.py
      - src/dexknot/sim/robot_world.py
      - ${synth.catalog}
    params:
      - seed
      - check_knots
      - synth.catalog
      - synth.physics
      - synth.start
      - synth.world
      - synth.depth_noise
      - synth.deformation
      - synth.hand
      - synth.width
      - synth.height
      - expert.script
      - expert.steps
      - robot
      - knot
    outs:
      - ${check_knots.report}:
          cache: false
      - ${check_knots.figure}:
          cache: false
    metrics:
      - ${check_knots.metrics}:
          cache: false
  ingest:
    cmd: python stages/ingest.py
    deps:
      - stages/ingest.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/ingest.py
      - src/dexknot/io/realsense.py
      - src/dexknot/io/recording.py
      - src/dexknot/io/store.py
      - src/dexknot/pipeline.py
      - ${ingest.recordings_dir}
    params:
      - ingest
    outs:
      - ${ingest.out_dir}
      - ${ingest.report}:
          cache: false
    metrics:
      - ${ingest.metrics}:
          cache: false
  track:
    cmd: python stages/track.py
    deps:
      - stages/track.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/recording.py
      - src/dexknot/io/store.py
      - src/dexknot/io/track_store.py
      - src/dexknot/perception/__init__.py
      - src/dexknot/perception/backends.py
      - src/dexknot/perception/geometry.py
      - src/dexknot/perception/point_tracking.py
      - src/dexknot/perception/segmentation.py
      - src/dexknot/perception/tracking_metrics.py
      - src/dexknot/perception/tracking_report.py
      - src/dexknot/perception/video_tracks.py
      - src/dexknot/pipeline.py
      - ${ingest.out_dir}
    params:
      - seed
      - ingest.out_dir
      - track
      - cloud
    outs:
      - ${track.out_dir}
      - ${track.report}:
          cache: false
      - ${track.figures_dir}/tracking_error.png
    metrics:
      - ${track.metrics}:
          cache: false
  pairs:
    cmd: python stages/pairs.py
    deps:
      - stages/pairs.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/correspondence/__init__.py
      - src/dexknot/correspondence/pairs.py
      - src/dexknot/correspondence/pairs_stage.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/track_store.py
      - src/dexknot/pipeline.py
      - ${track.out_dir}
    params:
      - seed
      - track.out_dir
      - pairs
    outs:
      - ${pairs.out_dir}
    metrics:
      - ${pairs.metrics}:
          cache: false
  train_encoder:
    cmd: python stages/train_encoder.py
    deps:
      - stages/train_encoder.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/fingerprint.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/correspondence
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/track_store.py
      - src/dexknot/pipeline.py
      - src/dexknot/training/__init__.py
      - src/dexknot/training/encoder_module.py
      - src/dexknot/training/encoder_stage.py
      - src/dexknot/training/optim.py
      - src/dexknot/training/progress.py
      - src/dexknot/training/train_encoder.py
      - ${track.out_dir}
      - ${pairs.out_dir}
    params:
      - seed
      - track.out_dir
      - pairs.out_dir
      - pairs.exclude_deformations
      - encoder
    outs:
      - ${encoder.out_dir}
      - ${encoder.checkpoint_dir}:
          persist: true
      - ${encoder.report}:
          cache: false
      - ${encoder.figures_dir}/encoder_feature_field.png
      - ${encoder.figures_dir}/encoder_identification.png
    metrics:
      - ${encoder.metrics}:
          cache: false
  demos:
    cmd: python stages/demos.py
    deps:
      - stages/demos.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/joints.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/correspondence/__init__.py
      - src/dexknot/correspondence/bundle.py
      - src/dexknot/correspondence/dataset.py
      - src/dexknot/correspondence/identification.py
      - src/dexknot/correspondence/pairs.py
      - src/dexknot/correspondence/pointnet2.py
      - src/dexknot/correspondence/track_pairs.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/io/demo_store.py
      - src/dexknot/io/recording.py
      - src/dexknot/io/track_store.py
      - src/dexknot/perception/__init__.py
      - src/dexknot/perception/backends.py
      - src/dexknot/perception/geometry.py
      - src/dexknot/perception/hand_motion.py
      - src/dexknot/perception/identification_cloud.py
      - src/dexknot/perception/online_keypoints.py
      - src/dexknot/perception/point_tracking.py
      - src/dexknot/perception/segmentation.py
      - src/dexknot/perception/self_filter.py
      - src/dexknot/pipeline.py
      - src/dexknot/policy/__init__.py
      - src/dexknot/policy/demo_preprocess.py
      - src/dexknot/robot
      - ${demos.demos_dir}
      - ${demos.encoder_checkpoint}
      - ${demos.reference}
    params:
      - seed
      - demos
      - cloud
      - encoder.similarity_threshold
      - track.tracker
      - track.keypoints
      - robot
    outs:
      - ${demos.out_dir}
      - ${demos.figures_dir}/demos_keypoint_error.png
      - ${demos.report}:
          cache: false
    metrics:
      - ${demos.metrics}:
          cache: false
  train_policy:
    foreach: ${trained_methods}
    do:
      cmd: python stages/train_policy.py ${item}
      deps:
        - stages/train_policy.py
        - src/dexknot/__init__.py
        - src/dexknot/config
        - src/dexknot/core/__init__.py
        - src/dexknot/core/errors.py
        - src/dexknot/core/fingerprint.py
        - src/dexknot/core/joints.py
        - src/dexknot/core/labels.py
        - src/dexknot/core/logs.py
        - src/dexknot/core/parallel.py
        - src/dexknot/core/seeds.py
        - src/dexknot/experiment_tracking.py
        - src/dexknot/io/__init__.py
        - src/dexknot/io/atomic.py
        - src/dexknot/io/demo_store.py
        - src/dexknot/pipeline.py
        - src/dexknot/policy/__init__.py
        - src/dexknot/policy/diffusion_policy.py
        - src/dexknot/policy/dit.py
        - src/dexknot/policy/fast_inference.py
        - src/dexknot/policy/normalizer.py
        - src/dexknot/policy/obs_encoders.py
        - src/dexknot/policy/unet1d.py
        - src/dexknot/policy/windows.py
        - src/dexknot/robot
        - src/dexknot/training/__init__.py
        - src/dexknot/training/checkpoint.py
        - src/dexknot/training/ema.py
        - src/dexknot/training/optim.py
        - src/dexknot/training/pinch_reading.py
        - src/dexknot/training/policy_module.py
        - src/dexknot/training/progress.py
        - src/dexknot/training/train_policy.py
        - ${demos.out_dir}
      params:
        - seed
        - demos.keypoint_source
        - policy.network
        - policy.train
        - policy.obs
        - policy.${item}
        - learning_curve.methods
        - robot
      outs:
        - ${policy.out_dir}/${item}
        - ${policy.snapshot_dir}/${item}
        - ${policy.figures_dir}/policy_${item}_samples.png
      metrics:
        - ${policy.metrics_dir}/train_policy_${item}.json:
            cache: false
  evaluate:
    cmd: python stages/evaluate.py
    deps:
      - stages/evaluate.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/joints.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/core/seeds.py
      - src/dexknot/correspondence/__init__.py
      - src/dexknot/correspondence/bundle.py
      - src/dexknot/correspondence/dataset.py
      - src/dexknot/correspondence/identification.py
      - src/dexknot/correspondence/pairs.py
      - src/dexknot/correspondence/pointnet2.py
      - src/dexknot/correspondence/track_pairs.py
      - src/dexknot/evaluation/__init__.py
      - src/dexknot/evaluation/closed_loop.py
      - src/dexknot/evaluation/eval_report.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/io/demo_store.py
      - src/dexknot/io/recording.py
      - src/dexknot/io/track_store.py
      - src/dexknot/perception/__init__.py
      - src/dexknot/perception/backends.py
      - src/dexknot/perception/geometry.py
      - src/dexknot/perception/hand_motion.py
      - src/dexknot/perception/identification_cloud.py
      - src/dexknot/perception/online_keypoints.py
      - src/dexknot/perception/point_tracking.py
      - src/dexknot/perception/segmentation.py
      - src/dexknot/perception/self_filter.py
      - src/dexknot/pipeline.py
      - src/dexknot/policy/__init__.py
      - src/dexknot/policy/closed_loop_inputs.py
      - src/dexknot/policy/controller.py
      - src/dexknot/policy/demo_preprocess.py
      - src/dexknot/policy/diffusion_policy.py
      - src/dexknot/policy/dit.py
      - src/dexknot/policy/fast_inference.py
      - src/dexknot/policy/normalizer.py
      - src/dexknot/policy/obs_encoders.py
      - src/dexknot/policy/unet1d.py
      - src/dexknot/robot
      - src/dexknot/sim/__init__.py
      - src/dexknot/sim/bag_model.py
      - src/dexknot/sim/camera.py
      - src/dexknot/sim/catalog.py
      - src/dexknot/sim/deformation.py
      - src/dexknot/sim/depth_noise.py
      - src/dexknot/sim/episode.py
      - src/dexknot/sim/expert.py
      - src/dexknot/sim/expert_demos.py
      - src/dexknot/sim/grasp.py
      - src/dexknot/sim/ik.py
      - src/dexknot/sim/keypoints.py
      - src/dexknot/sim/knot_check.py
      - src/dexknot/sim/knot_tug.py
      - src/dexknot/sim/manual_video.py
      - src/dexknot/sim/robot_world.py
      - src/dexknot/training/__init__.py
      - src/dexknot/training/checkpoint.py
      - ${evaluate.catalog}
      - ${evaluate.policy_dir}
      - ${demos.encoder_checkpoint}
      - ${demos.reference}
    params:
      - seed
      - evaluate
      - synth.catalog
      - synth.physics
      - synth.start
      - synth.world
      - synth.depth_noise
      - synth.deformation
      - synth.hand
      - synth.width
      - synth.height
      - expert.script
      - robot
      - knot
      - demos
      - cloud
      - encoder.similarity_threshold
      - track.tracker
      - track.keypoints
      - deploy.safety.max_joint_step
      - policy.control.plan_ahead_steps
    outs:
      - ${evaluate.report}:
          cache: false
      - ${evaluate.tables_dir}/seen.md:
          cache: false
      - ${evaluate.tables_dir}/unseen.md:
          cache: false
      - ${evaluate.figures_dir}/eval_rollouts.gif
    metrics:
      - ${evaluate.metrics}:
          cache: false
    plots:
      - ${evaluate.plots_dir}/eval_success.json:
          cache: false
          x: state
          y: success_rate
          template: bar_horizontal
      - ${evaluate.plots_dir}/eval_stage_reach.json:
          cache: false
          x: stage
          y: reach_rate
      - ${evaluate.figures_dir}/eval_success.png:
          cache: false
      - ${evaluate.figures_dir}/eval_stage_reach.png:
          cache: false
  learning_curve:
    cmd: python stages/learning_curve.py
    deps:
      - stages/learning_curve.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core
      - src/dexknot/correspondence/__init__.py
      - src/dexknot/correspondence/bundle.py
      - src/dexknot/correspondence/dataset.py
      - src/dexknot/correspondence/identification.py
      - src/dexknot/correspondence/pairs.py
      - src/dexknot/correspondence/pointnet2.py
      - src/dexknot/correspondence/track_pairs.py
      - src/dexknot/evaluation/__init__.py
      - src/dexknot/evaluation/closed_loop.py
      - src/dexknot/evaluation/eval_report.py
      - src/dexknot/evaluation/learning_curve.py
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/io/demo_store.py
      - src/dexknot/io/recording.py
      - src/dexknot/io/track_store.py
      - src/dexknot/perception/__init__.py
      - src/dexknot/perception/backends.py
      - src/dexknot/perception/geometry.py
      - src/dexknot/perception/hand_motion.py
      - src/dexknot/perception/identification_cloud.py
      - src/dexknot/perception/online_keypoints.py
      - src/dexknot/perception/point_tracking.py
      - src/dexknot/perception/segmentation.py
      - src/dexknot/perception/self_filter.py
      - src/dexknot/pipeline.py
      - src/dexknot/policy
      - src/dexknot/robot
      - src/dexknot/sim/__init__.py
      - src/dexknot/sim/bag_model.py
      - src/dexknot/sim/camera.py
      - src/dexknot/sim/catalog.py
      - src/dexknot/sim/deformation.py
      - src/dexknot/sim/depth_noise.py
      - src/dexknot/sim/episode.py
      - src/dexknot/sim/expert.py
      - src/dexknot/sim/expert_demos.py
      - src/dexknot/sim/grasp.py
      - src/dexknot/sim/ik.py
      - src/dexknot/sim/keypoints.py
      - src/dexknot/sim/knot_check.py
      - src/dexknot/sim/knot_tug.py
      - src/dexknot/sim/manual_video.py
      - src/dexknot/sim/robot_world.py
      - src/dexknot/training/__init__.py
      - src/dexknot/training/checkpoint.py
      - src/dexknot/training/ema.py
      - src/dexknot/training/optim.py
      - src/dexknot/training/pinch_reading.py
      - src/dexknot/training/policy_module.py
      - src/dexknot/training/progress.py
      - src/dexknot/training/train_policy.py
      - ${evaluate.catalog}
      - ${policy.snapshot_dir}
      - ${demos.encoder_checkpoint}
      - ${demos.reference}
    params:
      - seed
      - learning_curve
      - policy.snapshot_dir
      - evaluate
      - synth.catalog
      - synth.physics
      - synth.start
      - synth.world
      - synth.depth_noise
      - synth.deformation
      - synth.hand
      - synth.width
      - synth.height
      - expert.script
      - robot
      - knot
      - demos
      - cloud
      - encoder.similarity_threshold
      - track.tracker
      - track.keypoints
      - deploy.safety.max_joint_step
      - policy.control.plan_ahead_steps
    metrics:
      - ${learning_curve.metrics}:
          cache: false
    plots:
      - ${learning_curve.figure}:
          cache: false
  deploy:
    cmd: python stages/deploy.py
    deps:
      - stages/deploy.py
      - src/dexknot/__init__.py
      - src/dexknot/config
      - src/dexknot/core/__init__.py
      - src/dexknot/core/camera.py
      - src/dexknot/core/errors.py
      - src/dexknot/core/joints.py
      - src/dexknot/core/keypoints.py
      - src/dexknot/core/labels.py
      - src/dexknot/core/logs.py
      - src/dexknot/core/parallel.py
      - src/dexknot/correspondence/__init__.py
      - src/dexknot/correspondence/bundle.py
      - src/dexknot/correspondence/dataset.py
      - src/dexknot/correspondence/identification.py
      - src/dexknot/correspondence/pairs.py
      - src/dexknot/correspondence/pointnet2.py
      - src/dexknot/correspondence/track_pairs.py
      - src/dexknot/deploy
      - src/dexknot/experiment_tracking.py
      - src/dexknot/io/__init__.py
      - src/dexknot/io/atomic.py
      - src/dexknot/io/track_store.py
      - src/dexknot/perception/__init__.py
      - src/dexknot/perception/backends.py
      - src/dexknot/perception/geometry.py
      - src/dexknot/perception/hand_motion.py
      - src/dexknot/perception/identification_cloud.py
      - src/dexknot/perception/online_keypoints.py
      - src/dexknot/perception/point_tracking.py
      - src/dexknot/perception/segmentation.py
      - src/dexknot/perception/self_filter.py
      - src/dexknot/pipeline.py
      - src/dexknot/policy/__init__.py
      - src/dexknot/policy/diffusion_policy.py
      - src/dexknot/policy/dit.py
      - src/dexknot/policy/fast_inference.py
      - src/dexknot/policy/normalizer.py
      - src/dexknot/policy/obs_encoders.py
      - src/dexknot/policy/unet1d.py
      - src/dexknot/robot
      - src/dexknot/training/__init__.py
      - src/dexknot/training/checkpoint.py
      - ${deploy.policy_dir}/${deploy.method}
      - ${deploy.encoder_dir}
      - ${evaluate.metrics}
      - ${evaluate.tables_dir}/seen.md
      - ${evaluate.tables_dir}/unseen.md
    params:
      - seed
      - deploy
      - policy
      - demos.keypoint_source
      - encoder.similarity_threshold
      - demos.identify_cloud
      - demos.policy_cloud
      - cloud
      - demos.image_size
      - demos.robot_self_filter_margin_m
      - demos.robot_self_filter_stride_px
      - demos.identify_min_component_px
      - demos.guard
      - robot
      - track.tracker
      - track.keypoints
      - track.segmentation
    outs:
      - ${deploy.bundle_dir}
      - ${deploy.report}:
          cache: false
    metrics:
      - ${deploy.metrics}:
          cache: false
