"""Deformation-state labels of the bag (paper, Sec. IV): the order used in every table."""

DEFORMATION_LABELS = ("VC", "HC", "DC", "TF", "IF")
