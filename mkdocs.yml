# The docs site: `make docs` builds it strictly (a broken link or a page left out of nav fails).
site_name: aoc — active perception for ambiguous objects classification
docs_dir: docs
site_dir: .cache/site
strict: true
theme: readthedocs
exclude_docs: |
  *.json
nav:
  - Home: index.md
  - Stages and artifacts: stages.md
  - Your own objects: own-objects.md
  - The view encoder: encoder.md
  - Active classification: active.md
  - On the robot: robot.md
  - Recordings and the detector: recordings.md
  - Failure and recovery: failures.md
  - Scaling out: scaling.md
  - Benchmarks: benchmarks.md
  - Measured results: results.md
  - Limits and the paper: method.md
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
