# @package _global_
# The paper's sizes (128 px crops, AAE 128/256/256/512); meant for a GPU workstation.
objects:
  tex_px: 2048
render:
  n_directions: 2000
  n_inplane: 10
  size: 128
  chunk: 256
