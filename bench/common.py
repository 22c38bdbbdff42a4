"""Helpers shared by the benchmarks: compose the real config, merge figures into bench.json."""

import json
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

import stages.run  # noqa: F401  (registers ${aoc_root:})

ROOT = Path(__file__).resolve().parents[1]


def config(*overrides: str):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def record(figures: dict, path: Path = ROOT / "bench.json") -> None:
    data = json.loads(path.read_text()) if path.is_file() else {}
    data.update(figures)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
