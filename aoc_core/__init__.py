"""aoc_core: the library behind the active-perception pipeline.

Pure logic that takes arrays, meshes and plain parameters. It never reads Hydra configs and never
decides where files go; the thin modules in ``stages/`` do that.
"""

__version__ = "0.1.0"
