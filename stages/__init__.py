"""One short module per pipeline stage: read inputs, call aoc_core, write outputs.

Each declares ``NAME``, ``VERSION``, ``PARAMS`` (config subtrees in its cache key), ``CODE`` (the
aoc_core modules whose source enters the key) and ``run(ctx)``. ``pipeline.yaml`` wires them.
"""
