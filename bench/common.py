"""Helpers shared by the benchmarks: compose the real config, merge figures into bench.json."""

import json
import os
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from aoc.app import ROOT, compose


def config(*overrides: str):
    return compose(overrides=list(overrides))


def record(figures: dict, path: Path = ROOT / "bench.json") -> None:
    data = json.loads(path.read_text()) if path.is_file() else {}
    data.update(figures)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def python_loop_s() -> float:
    """Seconds of a pure-Python loop of 10^7 additions: how fast this machine is right now, so that
    timings taken at different times on a shared machine can be compared."""
    t0, x = time.perf_counter(), 0
    for i in range(10**7):
        x += i
    return time.perf_counter() - t0
