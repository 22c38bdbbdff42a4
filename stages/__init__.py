"""One short module per pipeline stage: read inputs, call aoc_core, write outputs.

Each declares ``NAME``, ``VERSION``, ``PARAMS`` (config subtrees in its cache key), ``OUTPUTS``
(what it must write) and ``run(ctx)``; the code in its key is every project module it imports,
found by :mod:`aoc_core.runner.cachekey`. ``pipeline.yaml`` wires them.
"""
