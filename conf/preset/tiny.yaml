# @package _global_
# Seconds on a laptop: for the tests and CI. Numbers too small to mean anything.
objects:
  tex_px: 256
render:
  n_directions: 12
  n_inplane: 2
  size: 32
  chunk: 8
