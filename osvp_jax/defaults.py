"""Defaults that several stages share, defined once: the pipeline passes its own values down, and a
stage used on its own falls back to these."""

D_STAR = 0.25  # [m] the standoff d* (Sec. IV): the view space's, the replanner's and the metrics'
TABLE_HEIGHT = 0.0  # [m] z of the table top in the robot's base frame (the robot's mounting plane)
