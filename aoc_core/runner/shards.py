"""Sharded stages: the same work split into index ranges that run as separate jobs.

A stage that can be sharded defines three functions besides ``run``:

* ``units(ctx) -> list``: its work units in a fixed order (picklable, e.g. one chunk of views),
* ``compute(unit) -> dict``: the result of one unit, depending on nothing else,
* ``assemble(ctx, results) -> summary``: writes the artifact from every unit's result, in order.

``run`` is ``assemble(ctx, map_units(compute, units(ctx), workers))`` (:func:`run_all`). Shard ``i`` of ``n``
computes the units ``[i * N // n, (i + 1) * N // n)`` and saves their results under
``<key>.parts/<i>-of-<n>/`` as data only (``arrays.npz`` read with ``allow_pickle=False`` and
``fields.json``), atomically, with a small manifest holding their sha256: a part is checked against it
before assembly, so a file planted or damaged in a shared folder is refused, never executed; once
all ``n`` parts exist, the next ordinary run of the stage assembles them instead of computing. Since every unit's result
depends only on the unit, the artifact is bit-identical for any number of shards and workers.
Shards run as Hydra multirun jobs (``-m shard.count=4 shard.index=0,1,2,3``) on any launcher:
the basic one, ``hydra/launcher=joblib`` (local processes) or ``submitit_slurm`` (a cluster).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from aoc_core.data import store


def shardable(module) -> bool:
    return all(hasattr(module, f) for f in ("units", "compute", "assemble"))


def map_units(compute, units: list, workers: int = 1):
    """Yield ``compute(unit)`` for every unit, in order, in ``workers`` spawned processes."""
    from aoc_core.runner import workers as pool

    yield from pool.imap(compute, units, workers)


def run_all(module, ctx, desc: str, size, mapper=None):
    """``module.assemble(ctx, ...)`` over the results of every unit, computed in ``ctx.workers``
    processes behind a progress bar; ``size(unit)`` counts a unit's views. ``mapper(units, workers)``
    replaces :func:`map_units` where a stage computes its units another way."""
    from tqdm import tqdm

    work = module.units(ctx)
    results = mapper(work, ctx.workers) if mapper else map_units(module.compute, work, ctx.workers)
    bar = tqdm(total=sum(map(size, work)), desc=desc, unit="view", disable=not ctx.progress, leave=False)

    def counted():
        for unit, result in zip(work, results):
            bar.update(size(unit))
            yield result

    try:
        return module.assemble(ctx, counted())
    finally:
        bar.close()


def parts_folder(final: Path) -> Path:
    return final.with_name(final.name + ".parts")


def part_path(final: Path, index: int, count: int) -> Path:
    return parts_folder(final) / f"{index:04d}-of-{count:04d}"


def unit_range(n_units: int, index: int, count: int) -> range:
    if not (count >= 1 and 0 <= index < count):
        raise ValueError(f"shard.index must be in [0, shard.count), got index={index} count={count}")
    return range(index * n_units // count, (index + 1) * n_units // count)


def run_shard(module, ctx, index: int, count: int, workers: int = 1) -> tuple[str, Path]:
    """Compute shard ``index`` of ``count`` of the stage for ``ctx`` (``ctx.out`` = the final folder)."""
    final = ctx.out
    dest = part_path(final, index, count)
    if (dest / store.MANIFEST).is_file():
        return "skipped", dest
    units = module.units(ctx)
    mine = unit_range(len(units), index, count)
    results = list(map_units(module.compute, [units[i] for i in mine], workers))
    tmp = store.temporary_folder(dest)
    try:
        save_results(tmp, results)
        store.write_json(
            tmp / store.MANIFEST,
            {
                "stage": ctx.stage,
                "key": final.name,
                "index": index,
                "count": count,
                "units": [mine.start, mine.stop],
                "of_units": len(units),
                "files": {n: store.file_digest(tmp / n) for n in PART_FILES},
            },
        )
        if (dest / store.MANIFEST).is_file():  # a duplicate job finished first
            shutil.rmtree(tmp)
        else:
            shutil.rmtree(dest, ignore_errors=True)
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return "ran", dest


PART_FILES = ("arrays.npz", "fields.json")


class ShardError(ValueError):
    """A shard part that does not match its manifest or holds something other than plain data."""


def save_results(folder: Path, results: list[dict]) -> None:
    """Unit results as data: numpy arrays in ``arrays.npz``, everything else (str, int, float,
    lists) in ``fields.json``."""
    arrays, fields = {}, []
    for i, r in enumerate(results):
        plain = {}
        for k, v in r.items():
            if isinstance(v, np.ndarray):
                arrays[f"{i}/{k}"] = v
            else:
                plain[k] = store.plain(v.item() if isinstance(v, np.generic) else v)
        fields.append(plain)
    np.savez(folder / "arrays.npz", **arrays)
    (folder / "fields.json").write_text(json.dumps(fields))


def load_part(folder: Path) -> list[dict]:
    """The unit results of one part, after checking its files against its manifest."""
    manifest = store.read_manifest(folder)
    expected = manifest.get("files") or {}
    for name in PART_FILES:
        if name not in expected or not (folder / name).is_file() or store.file_digest(folder / name) != expected[name]:
            raise ShardError(
                f"{folder}: {name} does not match the part's manifest (damaged or replaced); "
                f"delete {folder} and rerun that shard"
            )
    fields = json.loads((folder / "fields.json").read_text())
    try:
        npz = np.load(folder / "arrays.npz", allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ValueError("not an npz archive")
        with npz:
            arrays = {k: npz[k] for k in npz.files}
    except (ValueError, OSError) as e:
        raise ShardError(f"{folder}: arrays.npz holds objects, not plain arrays ({e})") from e
    per_unit: list[dict] = [{} for _ in fields]
    for key, value in arrays.items():
        i, _, name = key.partition("/")
        if not (i.isdigit() and int(i) < len(per_unit) and name):
            raise ShardError(f"{folder}: arrays.npz holds {key!r}, which names no unit of the part")
        per_unit[int(i)][name] = value
    results = [plain | own for plain, own in zip(fields, per_unit)]
    if len(results) != manifest["units"][1] - manifest["units"][0]:
        raise ShardError(f"{folder}: {len(results)} unit results for units {manifest['units']}")
    return results


def complete_parts(final: Path) -> list[Path] | None:
    """The part folders of one complete set of shards of ``final``, in order, or None."""
    folder = parts_folder(final)
    if not folder.is_dir():
        return None
    done = [p for p in folder.iterdir() if (p / store.MANIFEST).is_file()]
    for count in sorted({int(p.name.split("-of-")[1]) for p in done}):
        parts = [part_path(final, i, count) for i in range(count)]
        if all((p / store.MANIFEST).is_file() for p in parts):
            return parts
    return None


def load_results(parts: list[Path]) -> list:
    results = []
    for p in parts:
        results += load_part(p)
    return results
