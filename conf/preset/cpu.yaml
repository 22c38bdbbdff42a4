# @package _global_
# The default main job on a 2-core laptop without a GPU: minutes, smaller inputs than the paper.
objects:
  tex_px: 1024
render:
  n_directions: 300
  n_inplane: 8
  size: 64
  chunk: 64
rank:
  # 8 x 26 + 1 = 209 renders a view (under a fifth of the reference schedule's 1080), spent on small steps: the first
  # two steps of the 0.4-rad schedule rarely improve on the codebook start, and its last steps still gain
  steps: 8
  radius: 0.18
