"""Typed readers of what one stage hands to the next, so that no stage reads another's manifest.

Each stage module declares the files it writes (``OUTPUTS``, glob patterns relative to its
artifact folder; the runner refuses to publish an artifact that lacks one). The readers below
open the ones other stages consume.
"""

from __future__ import annotations

import json
from pathlib import Path

from aoc_core import store

MESHES = "meshes.json"  # cleanup: per object, the counts before/after, extent_m and scale_to_m
HELDOUT = "heldout.json"  # codebook: per object, the orientation error on held-out rotations
CALIBRATION = "calibration.json"  # codebook: the similarity temperature fitted on augmented held-out views


def objects(folder: Path) -> list[dict]:
    """The group's objects as the stage that wrote ``folder`` saw them (``objects.json``)."""
    return json.loads((Path(folder) / "objects.json").read_text())


def meshes(cleanup_dir: Path) -> dict[str, dict]:
    """Per object, what ``cleanup`` measured: ``extent_m`` (3,), ``scale_to_m``, vertex/face counts."""
    return json.loads((Path(cleanup_dir) / MESHES).read_text())


def heldout(codebook_dir: Path) -> dict[str, dict]:
    """Per object, the codebook's orientation error on held-out random rotations."""
    return json.loads((Path(codebook_dir) / HELDOUT).read_text())


def temperature(codebook_dir: Path) -> float | None:
    """The codebook similarity's temperature (similarity / T is a log likelihood), or None."""
    path = Path(codebook_dir) / CALIBRATION
    return json.loads(path.read_text()).get("temperature") if path.is_file() else None


def params(folder: Path) -> dict:
    """The config subtrees the artifact in ``folder`` was computed from (its key's params)."""
    return store.read_manifest(Path(folder))["params"]


def missing_outputs(module, folder: Path) -> list[str]:
    """The patterns of ``module.OUTPUTS`` that match nothing in ``folder``."""
    return [p for p in getattr(module, "OUTPUTS", []) if not any(Path(folder).glob(p))]


def write(folder: Path, name: str, data) -> None:
    store.write_json(Path(folder) / name, data)
