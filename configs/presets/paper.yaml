# The paper's scale (on a GPU: `dexknot preset paper gpu`).
# 120 correspondence videos, the 4096-point encoder for up to 200 epochs, the full evaluation protocol.
synth:
  videos_per_bag_deformation: 4    # 4 x 6 bags x 5 states = 120 videos
  frames_per_video: 46
pairs:
  p_m: 0.001                        # the paper's rate (5520 frames: about 15 k pairs)
encoder:
  model:
    n_points: 4096                  # n_pc = 4096 (the track clouds' size)
    sa_npoints: [1024, 256, 64, 16] # a quarter per level, as at the default scale
  max_epochs: 200
  batch_size: 16
  early_stopping_patience: 20       # scaled with the epochs (5 of 8 at the default scale)
  report_frames_per_video: 20
evaluate:
  bags_per_set: 0                   # every bag: 3 seen + 3 unseen
  deformations: [VC, HC, DC, TF, IF]
  trials: 3                         # 3 bags x 3 trials = 9 per state and split
# policy.train.epochs: no paper value is known; raise it on a GPU until val/action_mse stops falling.
