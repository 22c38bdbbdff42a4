"""aoc_core: the library behind the active-perception pipeline.

Pure logic that takes arrays, meshes and plain parameters. It never reads Hydra configs and never
decides where files go; the thin modules in ``stages/`` do that. By concern:

- ``data``: the content-addressed store, the typed artifact readers, the BOP format, the figures;
- ``sim``: example objects, mesh cleanup, the renderers, the recording scene, the robot's reach;
- ``perception``: view encoders and codebooks, the ambiguity of label views, the classifiers, detection;
- ``active``: the object a robot calls, the policies, the next-view search and their evaluation;
- ``runner``: the DAG, cache keys from the code, the config schema, sharding and worker pools.
"""

__version__ = "0.1.0"
