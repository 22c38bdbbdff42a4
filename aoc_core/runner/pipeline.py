"""The DAG runner: content-keyed, cached stages read from ``pipeline.yaml``.

A stage is a module with ``NAME``, ``VERSION``, ``PARAMS`` (the dotted config paths it reads)
and ``run(ctx) -> dict``; optionally
``key_material(params) -> dict`` replacing its params in the key (e.g. by file digests).

key = sha256(stage name, version, declared params, keys of its inputs, hash of its code: see
:mod:`aoc_core.runner.cachekey`). Paths,
worker counts, timestamps and ``hydra.*`` never enter it. A stage runs only when no complete
artifact with its key exists (or when forced); its outputs go to a temporary folder that is renamed
into place with its manifest, so a crash leaves nothing that looks complete.
"""

from __future__ import annotations

import errno
import importlib
import os
import platform
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from omegaconf import DictConfig, OmegaConf

from aoc_core.data import artifacts, store
from aoc_core.runner import schema, shards
from aoc_core.runner import workers as workers_pool
from aoc_core.runner.cachekey import code_digest, declared_params, why_changed


class StageFailed(RuntimeError):
    """A stage raised; the message names the stage and the cause."""


# what a command-line tool reports in one line: bad input or config, a failed stage, a file problem
UserError = (StageFailed, ValueError, OSError, store.ArtifactError)


@dataclass
class StageSpec:
    name: str
    module: str
    deps: list[str] = field(default_factory=list)
    description: str = ""


@dataclass
class Context:
    """What a stage's ``run`` gets: its params, its inputs' folders, its output folder."""

    stage: str
    group: str
    cfg: DictConfig  # only the declared config subtrees, resolved
    inputs: dict[str, Path]
    out: Path
    workers: int = 1
    progress: bool = True
    gl_platform: str = "auto"
    trainer: dict | None = None  # Lightning Trainer settings (devices, strategy ...): never in a key
    work: Path | None = None  # scratch kept across failed attempts (e.g. checkpoints), removed on success


@dataclass
class Outcome:
    stage: str
    status: str  # "ran", "skipped", "would run"
    reason: str
    key: str
    path: Path
    wall_s: float = 0.0


def load_pipeline(path: Path) -> dict[str, StageSpec]:
    raw = yaml.safe_load(Path(path).read_text())
    stages = {name: StageSpec(name=name, **spec) for name, spec in raw["stages"].items()}
    for s in stages.values():
        for d in s.deps:
            if d not in stages:
                raise ValueError(f"{path}: stage {s.name!r} depends on unknown stage {d!r}")
    return stages


def execution_order(stages: dict[str, StageSpec], target: str) -> list[str]:
    """``target`` and everything upstream of it, dependencies first (``all``: every stage)."""
    if target != "all" and target not in stages:
        raise ValueError(f"unknown stage {target!r}; stages are: {', '.join(stages)} (or 'all')")
    order, seen = [], set()

    def visit(name, trail=()):
        if name in trail:
            raise ValueError(f"cycle in pipeline: {' -> '.join((*trail, name))}")
        if name not in seen:
            for d in stages[name].deps:
                visit(d, (*trail, name))
            seen.add(name)
            order.append(name)

    for name in stages if target == "all" else [target]:
        visit(name)
    return order


def run_pipeline(
    cfg: DictConfig,
    pipeline_file: Path,
    target: str = "all",
    dry_run: bool = False,
    force: str | None = None,
    workers: int = 1,
    progress: bool = True,
    gl_platform: str = "auto",
    trainer: dict | None = None,
    shard: tuple[int, int] | None = None,
    echo=print,
) -> list[Outcome]:
    """Run ``target`` and its upstream stages for ``cfg.group.name``; return one outcome each.

    ``shard=(index, count)``: compute only that shard of ``target`` (:mod:`aoc_core.runner.shards`); its
    upstream artifacts must be complete. The next ordinary run assembles a complete set of shards.
    """
    schema.check(OmegaConf.to_container(cfg, resolve=True))
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if workers > cores:  # each worker holds its own renderer and encoder (about 0.9 GB at the cpu preset)
        raise schema.ConfigError(f"workers: must be at most the {cores} cores this process may use, got {workers}")
    stages = load_pipeline(pipeline_file)
    order = execution_order(stages, target)
    if trainer and "spawn" in str(trainer.get("strategy", "")):
        import torch.multiprocessing

        # spawned DDP workers receive the model through shared memory; the default file-descriptor
        # strategy cannot pass empty tensors (some modules hold them)
        torch.multiprocessing.set_sharing_strategy("file_system")
    if force and force not in stages:
        raise ValueError(f"FORCE names unknown stage {force!r}; stages are: {', '.join(stages)}")
    group = cfg.group.name
    root = Path(cfg.artifacts_dir) / group
    keys, paths, outcomes = {}, {}, []
    intact: set[Path] = set()  # the artifacts this run wrote or checked: hashed once
    width = max(len(n) for n in order)
    with workers_pool.kept(workers):  # one pool of workers for every stage of this run
        for name in order:
            module = importlib.import_module(stages[name].module)
            params = declared_params(cfg, list(module.PARAMS))
            material = _material(name, module, params, {d: keys[d] for d in stages[name].deps}, code_digest(module))
            keys[name] = store.digest(material)[:16]
            final = paths[name] = root / name / keys[name]
            inputs = {d: paths[d] for d in stages[name].deps}
            if shard is not None and not dry_run and not (store.is_complete(final) and force != name):
                if name != target:
                    raise ValueError(
                        f"stage {name!r} is not complete; shard jobs need complete upstream artifacts: "
                        f"run `make {name}` first"
                    )
                if not shards.shardable(module):
                    raise ValueError(f"stage {name!r} cannot be sharded (it has no units/compute/assemble)")
                ctx = Context(
                    name, group, OmegaConf.create(params), inputs, final, workers, progress, gl_platform, trainer
                )
                status, part = shards.run_shard(module, ctx, *shard, workers=workers)
                outcome = Outcome(name, status, f"shard {shard[0]} of {shard[1]}", keys[name], part)
            else:
                trains = getattr(module, "trains", None)
                if trains and trains(params) and not dry_run and (force == name or not store.is_complete(final)):
                    workers_pool.release()  # it trains here: the idle workers' memory is its
                outcome = _step(
                    module,
                    params,
                    material,
                    inputs,
                    final,
                    group,
                    force=force == name,
                    dry_run=dry_run,
                    workers=workers,
                    progress=progress,
                    gl_platform=gl_platform,
                    trainer=trainer,
                    intact=intact,
                )
            if outcome.status == "ran":
                intact.add(outcome.path)
            outcomes.append(outcome)
            echo(_line(outcome, width))
    return outcomes


def run_keyed(
    module,
    params: dict,
    inputs: dict[str, Path],
    root: Path,
    group: str,
    force: bool = False,
    dry_run: bool = False,
    progress: bool = True,
    gl_platform: str = "auto",
    trainer: dict | None = None,
    echo=print,
) -> Outcome:
    """One stage outside the DAG, e.g. a tool over several groups (``aoc.groups``) or several configs
    (``aoc.summary``): the same key rule (name, version, params, its inputs' keys, its code),
    temporary folder, declared ``OUTPUTS`` and manifest as a DAG stage. ``inputs``: the artifact
    folders it reads (a folder's name is its key); the artifact is ``root/<key>``."""
    name = module.__spec__.name if getattr(module, "__spec__", None) else module.__name__  # also right as __main__
    inputs = {k: Path(p) for k, p in inputs.items()}
    material = _material(module.NAME, module, params, {k: p.name for k, p in inputs.items()}, code_digest(name))
    final = root / store.digest(material)[:16]
    outcome = _step(
        module,
        params,
        material,
        inputs,
        final,
        group,
        force=force,
        dry_run=dry_run,
        progress=progress,
        gl_platform=gl_platform,
        trainer=trainer,
    )
    echo(_line(outcome, len(module.NAME)))
    return outcome


def _material(name: str, module, params: dict, input_keys: dict[str, str], code: str) -> dict:
    """What a stage's key is the digest of (``key_material(params)`` replaces the params where a stage has it)."""
    hashed = module.key_material(params) if hasattr(module, "key_material") else params
    return {"stage": name, "version": module.VERSION, "params": hashed, "inputs": input_keys, "code": code}


def _step(
    module,
    params: dict,
    material: dict,
    inputs: dict[str, Path],
    final: Path,
    group: str,
    force: bool,
    dry_run: bool,
    intact: set[Path] | None = None,
    **context,
) -> Outcome:
    """One keyed stage, in the DAG or outside it: skip it when complete (unless forced), say why it
    would run on a dry run, else check its inputs' bytes and run and publish it. ``intact``: the
    artifacts already checked or written by this run (each is hashed once)."""
    complete = store.is_complete(final)
    if complete and not force:
        return Outcome(material["stage"], "skipped", "up to date", final.name, final)
    reason = "forced" if complete else why_changed(material, final.parent)
    if dry_run:
        return Outcome(material["stage"], "would run", reason, final.name, final)
    intact = set() if intact is None else intact
    for folder in inputs.values():  # a flipped byte upstream would be trained on without a word
        if folder not in intact:
            try:
                store.check_intact(folder)
            except store.ArtifactError as e:
                raise StageFailed(f"stage {material['stage']!r} cannot run: {e}") from e
            intact.add(folder)
    ctx = Context(material["stage"], group, OmegaConf.create(params), inputs, final, **context)
    return _run_stage(module, params, material, ctx, reason, replace=force)


def _remove_empty(*folders: Path) -> None:
    for folder in folders:
        try:
            folder.rmdir()  # only when empty
        except OSError:
            return


def _line(outcome: Outcome, width: int) -> str:
    wall = f" in {outcome.wall_s:.1f}s" if outcome.status == "ran" else ""
    return f"[{outcome.stage:<{width}}] {outcome.status} ({outcome.reason}){wall}  {outcome.path}"


def _run_stage(module, params: dict, material: dict, ctx: Context, reason: str, replace: bool = False) -> Outcome:
    """Run one stage into a temporary folder beside its final one (``ctx.out``) and publish it."""
    final = ctx.out
    try:
        tmp = ctx.out = store.temporary_folder(final)
    except store.ArtifactError as e:
        raise StageFailed(f"stage {ctx.stage!r} failed: {e}") from e
    ctx.work = final.with_name(final.name + ".work")
    t0 = time.perf_counter()
    parts = shards.complete_parts(final) if shards.shardable(module) else None
    if parts:
        reason = f"{reason}; assembled from {len(parts)} shards"
    try:
        summary = (module.assemble(ctx, shards.load_results(parts)) if parts else module.run(ctx)) or {}
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(final.parent, final.parent.parent)  # a failed first run leaves no empty folders
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        raise StageFailed(f"stage {ctx.stage!r} failed: {_describe(e)}") from e
    wall = time.perf_counter() - t0
    missing = artifacts.missing_outputs(module, tmp)
    if missing:
        shutil.rmtree(tmp, ignore_errors=True)
        raise StageFailed(f"stage {ctx.stage!r} failed: it did not write its declared outputs {missing}")
    extra = artifacts.undeclared_outputs(module, tmp)
    if extra:  # what a stage writes is its contract: a file no one declared is a file no reader knows
        shutil.rmtree(tmp, ignore_errors=True)
        shown = ", ".join(extra[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
        raise StageFailed(f"stage {ctx.stage!r} wrote files its OUTPUTS and OPTIONAL do not name: {shown}")
    manifest = {
        "stage": ctx.stage,
        "group": ctx.group,
        "key": final.name,
        "key_material": material,
        "params": params,
        "inputs": {d: {"key": p.name, "path": str(p)} for d, p in ctx.inputs.items()},
        "summary": summary,
        "wall_s": round(wall, 3),
        "trainer": ctx.trainer,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "source": source_revision(),
        "libraries": store.library_versions(),
        "python": platform.python_version(),
        "reason": reason,
    }
    try:
        store.publish(tmp, final, manifest, replace=replace)
    except OSError as e:
        raise StageFailed(f"stage {ctx.stage!r} failed: {_describe(e)}") from e
    shutil.rmtree(ctx.work, ignore_errors=True)
    if parts:
        shutil.rmtree(shards.parts_folder(final), ignore_errors=True)
    return Outcome(ctx.stage, "ran", reason, final.name, final, wall)


def source_revision() -> str | None:
    """The git revision of the project's source (``-dirty`` when tracked files differ from it), or
    None outside a git checkout: which code an artifact was computed with, for the results tables."""
    import subprocess

    try:
        r = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=Path(__file__).resolve().parents[1],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


def _describe(e: BaseException) -> str:
    """One line for the errors a user can act on (bad input, full disk, permissions); else a traceback."""
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"no space left on the device holding the artifacts ({e.filename or ''}); free space and rerun"
    if isinstance(e, OSError) and e.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
        return f"cannot write {e.filename or 'the artifacts'}: {e.strerror}"
    if isinstance(e, (ValueError, FileNotFoundError, store.ArtifactError)):
        return str(e)
    return f"{e}\n{traceback.format_exc()}"
