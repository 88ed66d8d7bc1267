"""Closed-loop evaluation of the policies in the simulated world, its tables and ablations,
and the labelled validation suite of the knot check."""
