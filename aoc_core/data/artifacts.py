"""Where every file of an artifact lives, and typed readers of what one stage hands the next.

Each stage module declares the files it writes (``OUTPUTS``, glob patterns relative to its
artifact folder; the runner refuses to publish an artifact that lacks one). The functions below
are the only place that joins those file names: a stage, a tool or the robot API asks them for a
store, a mesh or a table and never builds a path itself, so a layout changes in one place.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aoc_core.data import store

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


def training_threshold(classifier_dir: Path) -> float | None:
    """The ``split.threshold`` a classifier artifact was trained up to (None: not recorded)."""
    return params(classifier_dir).get("split", {}).get("threshold")


def missing_outputs(module, folder: Path) -> list[str]:
    """The patterns of ``module.OUTPUTS`` that match nothing in ``folder``."""
    return [p for p in getattr(module, "OUTPUTS", []) if not any(Path(folder).glob(p))]


def undeclared_outputs(module, folder: Path) -> list[str]:
    """The files in ``folder`` that neither ``module.OUTPUTS`` nor ``module.OPTIONAL`` (what a
    stage writes only with some settings) names: a file inside a matched folder (a zarr store, a
    log folder) counts as named."""
    from fnmatch import fnmatch

    patterns = [*getattr(module, "OUTPUTS", []), *getattr(module, "OPTIONAL", [])]
    out = []
    for f in sorted(p for p in Path(folder).rglob("*") if p.is_file()):
        rel = f.relative_to(folder)
        parts = [Path(*rel.parts[: i + 1]).as_posix() for i in range(len(rel.parts))]
        if not any(fnmatch(part, pat) and part.count("/") == pat.count("/") for part in parts for pat in patterns):
            out.append(rel.as_posix())
    return out


def write(folder: Path, name: str, data) -> None:
    store.write_json(Path(folder) / name, data)


# ---------------------------------------------------------------- where each file of an artifact lives
# The one place that knows these names: stages, tools and the robot API call the functions below
# (tests/test_layers.py fails on a join of one of these names anywhere else).
MESH = "mesh.obj"  # objects, cleanup: per object, with its MTL and texture beside it
DIFF_MASK = "diff_mask.png"  # objects, cleanup: per object, texture-space, white where it differs
VIEWS = "views.zarr"  # render: per object
CODEBOOK = "codebook.zarr"  # codebook: per object
RANK = "rank.zarr"  # rank: per object
SPLIT = "split.zarr"  # split: per object
REACH = "reach.zarr"  # reachability: per object, the candidate poses
RECORDED = "recorded.zarr"  # reachability: the poses of the recorded active scenes
BOP = "bop"  # record: the BOP dataset
SCENES = "scenes.json"  # record: object, placement, elevation and azimuth of every recorded image
MODEL = "model.json"  # classifier: classes, architecture, input size
FILE_NAMES = (MESH, DIFF_MASK, VIEWS, CODEBOOK, RANK, SPLIT, REACH, RECORDED, SCENES, MODEL, "objects.json")


def mesh_file(folder: Path, name: str) -> Path:
    """Object ``name``'s mesh in an ``objects`` or ``cleanup`` artifact."""
    return Path(folder) / name / MESH


def diff_mask_file(folder: Path, name: str) -> Path:
    """Object ``name``'s difference mask in an ``objects`` or ``cleanup`` artifact (it may not exist)."""
    return Path(folder) / name / DIFF_MASK


def hull(cleanup_dir: Path, name: str) -> np.ndarray:
    """``(V, 3)`` metres: the convex hull of object ``name``'s cleaned mesh (what its crops frame)."""
    import trimesh

    return np.asarray(trimesh.load(mesh_file(cleanup_dir, name), force="mesh").convex_hull.vertices)


def _zarr(folder: Path, name: str | None, file: str, mode: str):
    path = Path(folder) / name / file if name is not None else Path(folder) / file
    if mode == "w":
        path.parent.mkdir(parents=True, exist_ok=True)
    return store.open_zarr(path, mode=mode)


def views(render_dir: Path, name: str, mode: str = "r"):
    """Object ``name``'s rendered views (``rgb (N, S, S, 3)``, ``mask``, ``R``, ``diff_fraction`` ...)."""
    return _zarr(render_dir, name, VIEWS, mode)


def codebook_path(codebook_dir: Path, name: str) -> Path:
    """Where object ``name``'s codebook store lies (workers open it themselves)."""
    return Path(codebook_dir) / name / CODEBOOK


def codebook(codebook_dir: Path, name: str, mode: str = "r"):
    """Object ``name``'s codebook (``embeddings (M, D)``, ``R (M, 3, 3)``, ``direction_index``)."""
    return _zarr(codebook_dir, name, CODEBOOK, mode)


def rank(rank_dir: Path, name: str, mode: str = "r"):
    """Object ``name``'s ranking (``direction``, ``ambiguity``, ``raw_similarity``, ``matched_object`` ...)."""
    return _zarr(rank_dir, name, RANK, mode)


def split(split_dir: Path, name: str, mode: str = "r"):
    """Object ``name``'s training views (``index`` into its views, ``ambiguity`` of every view)."""
    return _zarr(split_dir, name, SPLIT, mode)


def reach(reach_dir: Path, name: str, mode: str = "r"):
    """Which candidate poses around object ``name`` the robot reaches (``R_w2c``, ``t_w2c``, ``reachable`` ...)."""
    return _zarr(reach_dir, name, REACH, mode)


def recorded_reach(reach_dir: Path, mode: str = "r"):
    """Which poses of the recorded active scenes the robot reaches."""
    return _zarr(reach_dir, None, RECORDED, mode)


def bop_root(record_dir: Path) -> Path:
    """The BOP dataset of a ``record`` artifact (``camera.json``, ``models/``, the splits)."""
    return Path(record_dir) / BOP


def recorded_scenes(record_dir: Path, split: str = "active") -> list:
    """Object, placement, elevation and azimuth of every recorded image of ``split``."""
    return json.loads((bop_root(record_dir) / SCENES).read_text())[split]


def model_info(classifier_dir: Path) -> dict:
    """What a ``classifier`` artifact's network takes: classes, architecture, input size."""
    return json.loads((Path(classifier_dir) / MODEL).read_text())


def write_objects(folder: Path, listing: list[dict]) -> None:
    """The group's objects as this stage saw them (what :func:`objects` reads back)."""
    store.write_json(Path(folder) / "objects.json", listing)
