"""Helpers shared by the benchmarks: compose the real config, merge figures into bench.json."""

import json
import os
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from aoc.app import ROOT, compose


def config(*overrides: str):
    return compose(overrides=list(overrides))


def built(cfg, *targets: str) -> dict:
    """Each stage's artifact folder after running ``targets`` under ``cfg`` (what is complete is
    skipped), with the config's Lightning settings, as ``make <target>`` runs them."""
    from omegaconf import OmegaConf

    from aoc_core.runner.pipeline import run_pipeline

    trainer = OmegaConf.to_container(cfg.trainer, resolve=True)
    out = {}
    for target in targets:
        out |= {
            o.stage: o.path
            for o in run_pipeline(cfg, ROOT / "pipeline.yaml", target=target, progress=True, trainer=trainer)
        }
    return out


def train_classifier(cfg, paths: dict, steps: int) -> dict:
    """The classifier stage's training for ``steps`` batches on the split's views (``paths``: the
    ``render``, ``split`` and ``cleanup`` folders), into a temporary folder, so the artifacts are not
    touched. Returns the fit's figures and ``seconds``, the fit's own wall time."""
    import tempfile

    from aoc_core.data import artifacts
    from aoc_core.perception import classifier, classifier_training
    from aoc_core.sim import render

    c = cfg.classifier
    listing = artifacts.objects(paths["split"])
    settings = render.settings_of(paths["render"])
    views = classifier.training_views(paths["render"], paths["split"], paths["cleanup"], listing, c, settings, cfg.seed)
    module = classifier_training.classifier_from_config(c, len(listing), classifier.view_size(c, settings), cfg.seed)
    data = classifier.training_data(views.rgb, views.mask, views.labels, views.pose, c.get("twins", False))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        stats = classifier_training.train_classifier(
            module, data, Path(tmp) / "work", Path(tmp), steps, c.batch_size, cfg.seed, 10**9, dict(cfg.trainer), False
        )
        return stats | {"seconds": time.perf_counter() - t0}


def codebook_variant(text: str) -> tuple:
    """Compact codebooks as the benches name them, ``dims[/dtype[/refine]]``: ``"512"`` ->
    (512, "float32", None); ``"none/int8"`` -> (None, "int8", None), its shortlist scored again by
    default; ``"none/int8/0"`` -> (None, "int8", 0), the rounded rows' own similarities."""
    dims, dtype, refine = (text.split("/") + ["", ""])[:3]
    return (None if dims == "none" else int(dims), dtype or "float32", int(refine) if refine else None)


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


def recorded_frames(record: Path, count: int | None = None) -> list:
    """``(frame, candidates)`` of the recorded test_active frames of a record artifact, the
    candidates made once per scene. ``count``: that many frames spread evenly over them, and only
    those read from disk."""
    import numpy as np

    from aoc_core.active import nbv
    from aoc_core.data import bop

    ids = [(sc, i) for sc in bop.scenes(Path(record) / "bop" / "test_active") for i in sc.im_ids]
    if count is not None:
        ids = [ids[k] for k in np.linspace(0, len(ids) - 1, count).astype(int)]
    cands = {}
    for sc, _ in ids:
        if id(sc) not in cands:
            cands[id(sc)] = nbv.Candidates.from_scene(sc)
    return [(sc.frame(i), cands[id(sc)]) for sc, i in ids]
