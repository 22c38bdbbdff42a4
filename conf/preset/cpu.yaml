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
  # 10 x 26 + 1 = 261 renders a view (a quarter of the reference schedule's 1080), spent on small steps: the first
  # two steps of the 0.4-rad schedule rarely improve on the codebook start, and its last steps still gain (with 8
  # steps the last one still raised the best similarity on most views; 10 steps end at 0.3 degrees)
  steps: 10
  radius: 0.18
