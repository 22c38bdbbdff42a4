# @package _global_
defaults:
  - override /encoder: aae   # the paper's encoder

# The paper's sizes (128 px crops, AAE 128/256/256/512); meant for a GPU workstation.
# GPU run time: not measured yet (no GPU where this preset was written). On 2 CPU cores the
# paper-size AAE trains at ~4 images/s, i.e. 30000 steps x 64 would take about 5.5 days there.
objects:
  tex_px: 2048
cleanup:
  max_faces: null
render:
  n_directions: 2000
  n_inplane: 10
  size: 128
  chunk: 256
aae:
  filters: [128, 256, 256, 512]
  latent: 128
  batch_size: 64
  max_steps: 30000
  checkpoint_every: 1000
  light_variants: 2
  light_intensity: [2.0, 20.0]
codebook:
  n_directions: 4000   # the reference code: 4000 x 40 = 160,000 entries per object
  n_inplane: 40
  n_heldout: 500
  chunk: 1024
rank:
  n_directions: 300
record:
  trajectories:   # the paper: 3 x 128 for the classification test, 5 x 32 at 0.3 m for active vision
    classification: {radius_m: 0.5, elevations_deg: [20, 40, 60], azimuths: 128}
    active: {radius_m: 0.3, elevations_deg: [10, 25, 40, 55, 70], azimuths: 32}
classifier:
  arch: resnet18     # the paper's classifier
  batch_size: 64
  max_steps: 5000
  checkpoint_every: 500

active:
  policy: paper        # the paper's decision rule (the belief policy is beyond the paper)
