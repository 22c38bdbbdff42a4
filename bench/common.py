"""Helpers shared by the benchmarks: compose the real config, merge figures into bench.json."""

import json
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from aoc.app import ROOT, compose


def config(*overrides: str):
    return compose(overrides=list(overrides))


def record(figures: dict, path: Path = ROOT / "bench.json") -> None:
    data = json.loads(path.read_text()) if path.is_file() else {}
    data.update(figures)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
