"""Torch's threads sized to the cores that other processes leave free, while a long job runs.

A robot PC runs other processes. Linux gives every session (autogroup) an equal share of the CPU,
whatever its nice value, so a ``nice -n 19`` job started in another terminal takes a whole core.
Torch's OpenMP threads spin at every barrier while they wait for the slowest one: with two
threads on two cores and such a neighbour, one training step took 22x its quiet time here, and
with one thread 2.1x. :class:`ThreadGovernor` reads how much CPU the rest of the machine used
since its last look (``/proc/stat`` less this process's own time) and sets torch to the cores
left, never more than it started with, and back up when the neighbour stops.

Results on a loaded machine are those of a run on fewer threads: the same computation, with the
float rounding of that thread count (as for a machine with fewer cores). With one thread at the
start (the tests, ``threads=1``) it never changes anything.
"""

from __future__ import annotations

import os
import time

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _machine_busy_s() -> float | None:
    """CPU seconds every core of the machine spent busy since boot (None where /proc is absent)."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / _TICK  # guest time is already inside user time


def _own_busy_s() -> float:
    """CPU seconds of this process, every thread and every waited-for child."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def threads_for(max_threads: int, others: float) -> int:
    """Torch's threads when other processes keep ``others`` cores busy: the cores left of
    ``max_threads`` (half a core busy counts as one), at least one."""
    return max(1, min(max_threads, max_threads - round(others)))


class ThreadGovernor:
    """``tick()`` between steps: every ``every_s`` seconds, torch gets ``max_threads`` less the
    cores that other processes kept busy since the last look (rounded), at least one."""

    def __init__(self, max_threads: int | None = None, every_s: float = 2.0):
        import torch

        self.torch = torch
        self.max_threads = max_threads or torch.get_num_threads()
        self.every_s = every_s
        self.steps_at = {}  # threads -> how many ticks ran with that many
        self._last = self._sample()

    @staticmethod
    def _sample() -> tuple[float, float | None, float]:
        return time.monotonic(), _machine_busy_s(), _own_busy_s()

    def others(self, now: tuple[float, float | None, float]) -> float | None:
        """Cores kept busy by other processes between the last sample and ``now``."""
        (t0, m0, o0), (t1, m1, o1) = self._last, now
        if m0 is None or m1 is None or t1 <= t0:
            return None
        return max(0.0, ((m1 - m0) - (o1 - o0)) / (t1 - t0))

    def tick(self) -> int:
        """Adjust torch's threads if ``every_s`` has passed; returns the threads it runs with now."""
        n = self.torch.get_num_threads()
        if self.max_threads > 1:
            now = self._sample()
            if now[0] - self._last[0] >= self.every_s:
                busy = self.others(now)
                self._last = now
                if busy is not None:
                    n = threads_for(self.max_threads, busy)
                    if n != self.torch.get_num_threads():
                        self.torch.set_num_threads(n)
        self.steps_at[n] = self.steps_at.get(n, 0) + 1
        return n

    def restore(self) -> None:
        """Torch back at the threads it started with."""
        self.torch.set_num_threads(self.max_threads)
