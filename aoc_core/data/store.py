"""Artifacts on disk: zarr stores, manifests and content keys.

An artifact is a folder ``<root>/<group>/<stage>/<key>/`` holding the stage's outputs (zarr
stores, meshes, pictures) and ``manifest.json``. The manifest is written last and the folder is
renamed into place from a temporary name, so a folder without a manifest is never taken as done.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import socket
import time
from collections.abc import Mapping, Sequence
from importlib import metadata
from pathlib import Path

import numpy as np

MANIFEST = "manifest.json"
LIBRARIES = (
    "numpy",
    "torch",
    "torchvision",
    "pytorch-lightning",
    "hydra-core",
    "pyrender-maintained",
    "trimesh",
    "pymeshlab",
    "zarr",
    "scipy",
    "pillow",
    "kornia",
)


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


def plain(obj):
    """``obj`` with every mapping and sequence (an OmegaConf config among them) as dict and list."""
    if isinstance(obj, Mapping):
        return {str(k) if not isinstance(k, (int, str)) else k: plain(v) for k, v in obj.items()}
    if isinstance(obj, Sequence) and not isinstance(obj, (str, bytes)):
        return [plain(v) for v in obj]
    return obj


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


class ArtifactError(RuntimeError):
    """An artifact folder that cannot be written or read; the message says which and why."""


def _listing(folder: Path) -> dict[str, int]:
    """``relative path -> size`` of every file under ``folder`` except the manifest."""
    return {
        str(p.relative_to(folder)): p.stat().st_size
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p != folder / MANIFEST
    }


def file_table(folder: Path) -> dict[str, dict]:
    """What the manifest records of every output: ``relative path -> {size, sha256}``."""
    return {rel: {"size": size, "sha256": file_digest(folder / rel)} for rel, size in _listing(folder).items()}


def is_complete(folder: Path) -> bool:
    """A readable manifest, and every file it lists there with its recorded size.

    Sizes are checked on every read (cheap); :func:`verify` also checks the hashes.
    """
    try:
        manifest = read_manifest(folder)
    except (OSError, ValueError):
        return False
    files = manifest.get("files")
    if not isinstance(files, dict):
        return False
    for rel, entry in files.items():
        p = folder / rel
        try:
            if p.stat().st_size != entry["size"]:
                return False
        except (OSError, KeyError, TypeError):
            return False
    return True


def verify(folder: Path, names: list[str] | None = None) -> list[str]:
    """The files of a complete-looking artifact (``names`` of them, or all) whose bytes differ from
    the sha256 its manifest recorded: damage of the same size, which :func:`is_complete` cannot see."""
    files = read_manifest(folder).get("files", {})
    rels = [n for n in files if names is None or n in names]
    return [r for r in rels if not (folder / r).is_file() or file_digest(folder / r) != files[r]["sha256"]]


def read_manifest(folder: Path) -> dict:
    return json.loads((folder / MANIFEST).read_text())


def _finite(obj):
    """``obj`` with NaN and infinities as None: strict JSON, which every reader parses."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, Mapping):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (np.generic, np.ndarray)):
        return _finite(obj.tolist())
    return obj


def write_json(path: Path, obj) -> None:
    text = json.dumps(_finite(obj), indent=2, sort_keys=True, default=_json_default, allow_nan=False)
    path.write_text(text + "\n")


def check_intact(folder: Path, names: list[str] | None = None) -> None:
    """Raise :class:`ArtifactError` naming the damaged files of ``folder`` (see :func:`verify`)."""
    bad = verify(Path(folder), names)
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        stage_key = "/".join(Path(folder).parts[-2:])
        raise ArtifactError(
            f"artifact {stage_key} is damaged: {shown} differ from its manifest ({folder}); "
            f"delete that folder (or run with FORCE={Path(folder).parent.name}) and rerun"
        )


def read_verified_json(folder: Path, name: str):
    """A JSON file of a complete artifact, after checking its bytes against the manifest."""
    check_intact(folder, [name])
    return json.loads((Path(folder) / name).read_text())


_TMP = ".tmp-"


def _owner_alive(tmp: Path) -> bool:
    """Whether the process that made temporary folder ``tmp`` (``<name>.tmp-<host>-<pid>``) still runs."""
    m = re.search(r"\.tmp-(?P<host>.+)-(?P<pid>\d+)(-old)?$", tmp.name)
    if m is None or m["host"] != socket.gethostname():
        # another machine's job on a shared folder (or an old name): only its host can tell; wait a day
        try:
            return time.time() - tmp.stat().st_mtime < 86400
        except OSError:
            return False
    try:
        os.kill(int(m["pid"]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(parent: Path) -> list[Path]:
    """Remove temporary folders under ``parent`` left by killed or failed runs; return them."""
    removed = []
    if not parent.is_dir():
        return removed
    for tmp in parent.glob(f"*{_TMP}*"):
        if tmp.is_dir() and not _owner_alive(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
            removed.append(tmp)
    return removed


def temporary_folder(final: Path) -> Path:
    """A fresh temporary folder beside ``final``, unique to this process on this host.

    Leftovers of dead processes beside it are removed first (a kill -9 cannot clean up itself).
    """
    remove_stale(final.parent)
    tmp = final.with_name(f"{final.name}{_TMP}{socket.gethostname()}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        tmp.mkdir(parents=True)
    except OSError as e:
        if e.errno == errno.ENOSPC:
            raise ArtifactError(
                f"no space left on the device holding the artifacts ({final.parent}); free space and rerun"
            ) from e
        raise ArtifactError(f"cannot write artifacts under {final.parent}: {e.strerror or e}") from e
    return tmp


def publish(tmp: Path, final: Path, manifest: dict, replace: bool = False) -> None:
    """List ``tmp``'s files in the manifest, write it last and move ``tmp`` to ``final``.

    ``replace``: a complete ``final`` is replaced (FORCE); otherwise a complete ``final`` written
    meanwhile by a concurrent job with the same key is kept and ``tmp`` dropped. On any error
    ``tmp`` is removed and nothing at ``final`` changes.
    """
    try:
        write_json(tmp / MANIFEST, manifest | {"files": file_table(tmp)})
        if final.exists():
            if is_complete(final) and not replace:
                shutil.rmtree(tmp)
                return
            old = final.with_name(f"{final.name}{_TMP}{socket.gethostname()}-{os.getpid()}-old")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
