"""The one process pool: ``imap(fn, items, workers)`` in spawned processes, light to start.

Spawned (not forked): a forked child would inherit this process's GL state if it has rendered.
Each worker marks itself (``AOC_POOL_WORKER``) so that :mod:`aoc_core.render` skips preloading
torch and Lightning there: a worker runs one function, whose module's imports happen when the
first item arrives, before any GL context exists, so the import order that Mesa needs holds.
"""

from __future__ import annotations

import os

WORKER_ENV = "AOC_POOL_WORKER"


def in_worker() -> bool:
    return os.environ.get(WORKER_ENV) == "1"


def _mark_worker() -> None:
    os.environ[WORKER_ENV] = "1"


def imap(fn, items, workers: int = 1):
    """Yield ``fn(item)`` for every item, in order; ``workers > 1``: in that many processes."""
    if workers <= 1:
        yield from map(fn, items)
        return
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(workers, initializer=_mark_worker) as pool:
        yield from pool.imap(fn, items)
