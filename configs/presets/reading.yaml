# DexKnot's reading on 2 CPU cores (issue 18): the recipe of docs/results.md and 20 trials per seen cell.
# `dvc exp run` then trains DexKnot alone (two observation steps, 16 epochs, EMA snapshots at 8 and 16)
# and scores each snapshot on the learning curve's 120 seen VC/HC starts beside the expert (about 2 h);
# `dexknot data-scaling` adds 41 and 124 demonstrations on the same starts (about 3 h more).
trained_methods: [dexknot]
policy:
  network:
    n_obs_steps: 2
  train:
    epochs: 16
    snapshot_every_n_epochs: 8
evaluate:
  methods: [dexknot, oracle, random]
learning_curve:
  trials: 20
data_scaling:
  episodes_per_cell: [9, 25]
