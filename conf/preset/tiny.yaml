# @package _global_
# Seconds on a laptop: for the tests and CI. Numbers too small to mean anything.
objects:
  tex_px: 256
render:
  n_directions: 12
  n_inplane: 2
  size: 32
  chunk: 8
aae:
  filters: [8, 16, 16, 32]
  latent: 16
  batch_size: 8
  max_steps: 4
  checkpoint_every: 2
  light_variants: 1
codebook:
  n_directions: 20
  n_inplane: 2
  n_heldout: 4
  chunk: 16
rank:
  n_directions: 6
  steps: 2
  points: 2
  chunk: 3
record:
  camera: {width: 160, height: 120, fx: 153.75, fy: 153.75, cx: 79.5, cy: 59.5}
  placements: 2
  trajectories:
    classification: {radius_m: 0.5, elevations_deg: [30], azimuths: 4}
    active: {radius_m: 0.4, elevations_deg: [20, 50], azimuths: 3}
  distractors: 1
classifier:
  batch_size: 8
  max_steps: 3
  checkpoint_every: 2
  light_variants: 1
active:
  candidates: {radius_m: 0.4, elevations_deg: [20, 50], azimuths: 6}
  robot: {restarts: 2}
  offline: {random_runs: 3}
  online: {trials: 4}
