"""The one process pool: ``imap(fn, items, workers)`` in spawned processes, light to start.

Spawned (not forked): a forked child would inherit this process's GL state if it has rendered.
Each worker marks itself (``AOC_POOL_WORKER``) so that :mod:`aoc_core.sim.render` preloads only torch
and torchvision there, not Lightning: a worker runs one function, which loads its encoder (and
with it Lightning, for the AAE) before it renders, so the import order that Mesa needs holds.

Inside :func:`kept` (the runner holds it over a run's stages) every ``imap`` of that many workers
uses one pool, started once: a worker's start (Python, torch) took about 4 s of both cores, once
per stage and pass. Such a worker serves several functions, so it preloads Lightning too. The
runner ends the pool (:func:`release`) before a stage that trains, whose memory it would hold.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

WORKER_ENV = "AOC_POOL_WORKER"


def in_worker() -> bool:
    return os.environ.get(WORKER_ENV) in ("1", "kept")


def runs_one_function() -> bool:
    """A worker of one ``imap`` call alone (not of a pool :func:`kept` for several)."""
    return os.environ.get(WORKER_ENV) == "1"


def _mark_worker(kept: bool = False) -> None:
    os.environ[WORKER_ENV] = "kept" if kept else "1"
    _die_with_parent()


_KEPT: list[dict] = []  # the pools held open by kept(): {"workers": n, "pool": executor or None}


@contextmanager
def kept(workers: int):
    """Within it, every :func:`imap` of ``workers`` processes shares one pool, started at the first
    and shut down at the end. A pool whose call failed (an error, a dead worker, a caller that
    stopped early) is ended at once, and the next call starts another."""
    if workers <= 1:
        yield
        return
    holder = {"workers": workers, "pool": None}
    _KEPT.append(holder)  # release() ends its pool early
    try:
        yield
    finally:
        _KEPT.remove(holder)
        _end(holder)


def _die_with_parent() -> None:
    """Ask Linux to kill this process when its parent dies (``kill -9``, the OOM killer), so that no
    worker is left computing for nobody; elsewhere a no-op."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before the request was made
        os._exit(1)


@contextmanager
def _one_blas_thread():
    """The environment in which workers start: numpy's BLAS on one thread. The workers already
    fill the cores; a BLAS pool in each would put two threads on every core, and OpenBLAS's
    threads spin while they wait, so two workers ran slower than one."""
    keys = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    before = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class WorkerDied(RuntimeError):
    """A worker process ended without a result (killed, out of memory, a crash in native code)."""


def release() -> None:
    """End the pools that :func:`kept` holds, idle, now (the next call starts another): a stage
    that trains in this process wants the memory its workers hold (about 1.3 GB each at the cpu
    preset after the record stage)."""
    for holder in _KEPT:
        _end(holder)


def _end(holder: dict) -> None:
    """Shut down the pool ``holder`` keeps, if it has one; the next call starts another."""
    if holder["pool"] is not None:
        holder["pool"].shutdown(wait=True, cancel_futures=True)
        holder["pool"] = None


def imap(fn, items, workers: int = 1):
    """Yield ``fn(item)`` for every item, in order; ``workers > 1``: in that many processes.

    A worker that dies raises :class:`WorkerDied` here instead of leaving the caller waiting."""
    if workers <= 1:
        yield from map(fn, items)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    holder = next((h for h in reversed(_KEPT) if h["workers"] == workers), None)
    pool = None if holder is None else holder["pool"]
    if pool is None:
        pool = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_mark_worker, initargs=(holder is not None,)
        )
        if holder is not None:
            holder["pool"] = pool
    done = False
    try:
        with _one_blas_thread():  # the workers start in map(), with this environment
            results = pool.map(fn, items)
        yield from results
        done = True
    except BrokenProcessPool as e:
        raise WorkerDied(
            f"a worker process of {getattr(fn, '__qualname__', fn)} died without a result "
            "(killed, out of memory, or a crash in native code); rerun with workers=1 to see it"
        ) from e
    finally:  # an error, a signal or a caller that stopped early: the pool ends with its caller, now
        if not done:
            for p in list((pool._processes or {}).values()):
                if p.is_alive():
                    p.terminate()
            if holder is not None:
                holder["pool"] = None
        if not done or holder is None:
            pool.shutdown(wait=True, cancel_futures=True)
