"""The shape-agnostic correspondence encoder (paper, Sec. III-A): frame pairs from tracks,
the PointNet++ model, InfoNCE, the dataset, keypoint identification by feature matching,
the encoder bundle and its quality report. Its training loop is in :mod:`dexknot.training`."""
