# @package _global_
# The default main job on a 2-core laptop without a GPU: minutes, smaller inputs than the paper.
objects:
  tex_px: 1024
render:
  n_directions: 300
  n_inplane: 8
  size: 64
  chunk: 64
