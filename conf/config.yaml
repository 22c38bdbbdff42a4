# Main config. Compose with: group=<name> preset=<tiny|cpu|paper> and any key=value override.
defaults:
  - _self_
  - group: foodboxes
  - preset: cpu
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

# --- what to run (never part of a cache key) -------------------------------------------------
target: all            # a stage name from pipeline.yaml, or "all"; upstream stages run first
dry_run: false         # say for every stage whether it would run and why, run nothing
force: null            # a stage name to rerun even if its artifact is complete
workers: 1             # processes for render work; results are identical for any number
progress: true         # progress bars
gl_platform: auto      # auto (EGL, else OSMesa), egl or osmesa
root: ${aoc_root:}     # the project folder; relative paths in configs are resolved against the cwd
artifacts_dir: ${root}/artifacts

# --- what the stages compute (their declared subtrees enter the cache keys) ------------------
seed: 0

objects:
  tex_px: 1024         # texture side of generated objects, pixels

cleanup:
  merge_fraction: 1.0e-5          # merge vertices closer than this fraction of the bbox diagonal
  min_component_fraction: 0.02    # drop pieces smaller than this fraction of the bbox diagonal

render:
  n_directions: 300    # Fibonacci sphere directions
  n_inplane: 8         # in-plane rotation steps per direction (360 / n degrees apart)
  size: 64             # crop side in pixels
  crop_scale: 1.2      # crop side / longer side of the object's projected bounding box
  distance_factor: 1.5 # camera distance / norm of the object's bbox extents
  yfov: 1.0471975511965976   # pi/3, of the virtual 640 px full frame (reference code)
  full_px: 640
  light_intensity: 5.0 # directional light along the optical axis (reference code: 5 for codebooks)
  ambient: 0.35
  chunk: 64            # views per work unit and per zarr chunk

hydra:
  job:
    chdir: false
  output_subdir: null
  run:
    dir: .
  sweep:
    dir: ${artifacts_dir}/.sweeps
    subdir: ${hydra.job.num}
