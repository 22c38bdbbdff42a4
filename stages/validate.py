"""Stage ``validate``: the classifier on recorded frames, by the ambiguity of the view.

Reads a BOP split (the ``record`` stage's ``test_classification`` by default, or a user's own
recordings: ``validate.bop_split`` with ``validate.obj_ids``), crops each annotated object from
its known pose (``validate.crop=pose``, the paper's setting) or from its visible-mask box
(``crop=mask``, a perfect detector), classifies the crop, and looks up the ambiguity of the
ground-truth view (:mod:`aoc_core.perception.validation`). Writes ``metrics.json`` (accuracy and confusion
matrix per bucket ``lt_0.25``, ``lt_0.5``, ``lt_0.75``, ``all``; the largest fraction of
predictions given to one class; with ``validate.detector``, how well the RGB-D tabletop detector
finds the object in every frame with a depth image: the share of boxes with IoU >= 0.7 against the
visible mask's box, the median IoU, the position error), ``predictions.csv``, ``confusion.png``
and ``crops.png``.
"""

import csv
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aoc_core.data import artifacts, bop, report, store
from aoc_core.perception import validation
from aoc_core.runner import shards
from aoc_core.sim import render

# the classifier (torch, Lightning) is imported where the stage runs: the runner imports every stage to read
# its declarations, and a dry run or a cached stage should not pay ~10 s for them

NAME = "validate"
VERSION = 1
PARAMS = ["validate"]
OUTPUTS = ["metrics.json", "predictions.csv", "confusion.png", "crops.png"]  # checked before it publishes


def key_material(params: dict) -> dict:
    """A user's recordings are keyed by the content of every file of their scenes (annotations,
    images, depth, masks), not by where they lie."""
    split = params["validate"].get("bop_split")
    if not split:
        return params
    if not Path(split).is_dir():
        raise FileNotFoundError(f"validate.bop_split: {split} is not a folder")
    files = sorted(p for p in Path(split).glob("*/**/*") if p.is_file())
    digests = {str(p.relative_to(split)): store.file_digest(p) for p in files}
    return params | {"validate": params["validate"] | {"bop_split": None}, "recordings": digests or f"missing:{split}"}


def run(ctx) -> dict:
    from aoc_core.perception import classifier

    c = ctx.cfg.validate
    names = [o["name"] for o in artifacts.objects(ctx.inputs["classifier"])]
    model_info = artifacts.model_info(ctx.inputs["classifier"])
    net = classifier.load_model(ctx.inputs["classifier"])[1]
    settings = render.settings_of(ctx.inputs["render"])
    split = Path(c.bop_split) if c.bop_split else artifacts.bop_root(ctx.inputs["record"]) / "test_classification"
    obj_ids = {int(k): v for k, v in c.obj_ids.items()} if c.obj_ids else {k + 1: n for k, n in enumerate(names)}
    unknown = sorted(set(obj_ids.values()) - set(names))
    if unknown:
        raise ValueError(f"validate.obj_ids names objects {unknown} that the group does not have ({names})")
    hulls = {i: artifacts.hull(ctx.inputs["cleanup"], n) for i, n in obj_ids.items()}
    labels = {n: (g["direction"][:], g["ambiguity"][:]) for n in names for g in [artifacts.rank(ctx.inputs["rank"], n)]}
    scenes = bop.scenes(split)
    ignored = {int(i) for i in (c.get("ignore_obj_ids") or [])}
    unmapped = validation.unmapped_ids(scenes, obj_ids, ignored)
    if unmapped:
        raise ValueError(
            f"{split}: frames annotate obj_id {unmapped}, which validate.obj_ids ({obj_ids}) does not "
            "map to an object; map them, or list them in validate.ignore_obj_ids to leave them out"
        )
    total = sum(len(s.im_ids) for s in scenes)

    def mapper(fn, units):  # the scenes in the stage's worker processes (the tabletop detector is most of the time)
        return shards.map_units(fn, units, ctx.workers)

    with tqdm(total=total, desc="validate", unit="frame", disable=not ctx.progress) as bar:
        got = validation.recorded_crops(
            scenes, obj_ids, names, labels, hulls, c, model_info["size"], settings.crop_scale, bar=bar, mapper=mapper
        )
    if not got.crops:
        raise ValueError(f"{split}: no annotated object of the group ({sorted(obj_ids)}) in any frame")
    crops, truth, amb = np.stack(got.crops), np.array(got.truth), np.array(got.ambiguity)
    probs = classifier.predict(net, crops)
    pred = probs.argmax(1)
    metrics = validation.summary(truth, pred, amb, names, list(c.buckets))
    metrics |= {"split": str(split), "crop": c.crop, "detector": validation.detector_metrics(got.found)}
    store.write_json(ctx.out / "metrics.json", metrics)
    with open(ctx.out / "predictions.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "im_id", "object", "predicted", "confidence", "ambiguity"])
        for r, p, pr, a in zip(got.rows, pred, probs, amb):
            w.writerow([r["scene"], r["im_id"], r["object"], names[p], f"{pr[p]:.4f}", f"{a:.4f}"])
    report.confusion_figure(metrics["buckets"], names, ctx.out / "confusion.png")
    report.crops_sheet(crops, truth, pred, probs, amb, names, ctx.out / "crops.png")
    return {k: metrics[k] for k in ("accuracy", "n", "one_class_fraction", "detector")}
