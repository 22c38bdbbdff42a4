"""Artifacts on disk: zarr stores, manifests and content keys.

An artifact is a folder ``<root>/<group>/<stage>/<key>/`` holding the stage's outputs (zarr
stores, meshes, pictures) and ``manifest.json``. The manifest is written last and the folder is
renamed into place from a temporary name, so a folder without a manifest is never taken as done.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from importlib import metadata
from pathlib import Path

import numpy as np

MANIFEST = "manifest.json"
LIBRARIES = ("numpy", "torch", "torchvision", "pytorch-lightning", "hydra-core", "pyrender-maintained",
             "trimesh", "pymeshlab", "zarr", "scipy", "pillow", "kornia")


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def digest(obj) -> str:
    """sha256 of the canonical JSON of ``obj``."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def library_versions() -> dict[str, str]:
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def is_complete(folder: Path) -> bool:
    return (folder / MANIFEST).is_file()


def read_manifest(folder: Path) -> dict:
    return json.loads((folder / MANIFEST).read_text())


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def temporary_folder(final: Path) -> Path:
    """A fresh temporary folder beside ``final``, unique to this process."""
    tmp = final.with_name(f"{final.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def publish(tmp: Path, final: Path, manifest: dict) -> None:
    """Write the manifest into ``tmp`` and move it to ``final`` in one rename."""
    write_json(tmp / MANIFEST, manifest)
    if final.exists():
        if is_complete(final):  # a concurrent job finished the same key first: keep theirs
            shutil.rmtree(tmp)
            return
        shutil.rmtree(final)  # an incomplete leftover
    os.replace(tmp, final)


def open_zarr(path: Path, mode: str = "r"):
    import zarr

    if mode == "r" and not (Path(path) / "zarr.json").is_file():
        raise FileNotFoundError(f"{path}: not a zarr store (no zarr.json)")
    return zarr.open_group(str(path), mode=mode)


def create_arrays(group, specs: dict[str, tuple[tuple, str]], chunk_n: int):
    """Create arrays ``name -> (shape, dtype)`` chunked along their first axis by ``chunk_n``."""
    out = {}
    for name, (shape, dtype) in specs.items():
        chunks = (min(chunk_n, shape[0]) or 1, *shape[1:])
        out[name] = group.create_array(name, shape=shape, chunks=chunks, dtype=dtype)
    return out
