"""Stage ``validate``: the classifier on recorded frames, by the ambiguity of the view.

Reads a BOP split (the ``record`` stage's ``test_classification`` by default, or a user's own
recordings: ``validate.bop_split`` with ``validate.obj_ids``), crops each annotated object from
its known pose (``validate.crop=pose``, the paper's setting) or from its visible-mask box
(``crop=mask``, a perfect detector), classifies the crop, and looks up the ambiguity of the
ground-truth view: the rank stage's label view of the true object nearest to the camera's
direction. Writes ``metrics.json`` (accuracy and confusion matrix per bucket ``lt_0.25``,
``lt_0.5``, ``lt_0.75``, ``all``; the largest fraction of predictions given to one class; with
``validate.detector``, how well the RGB-D tabletop detector finds the object in every frame with a
depth image: the share of boxes with IoU >= 0.7 against the visible mask's box, the median IoU, the
position error), ``predictions.csv``, ``confusion.png`` and ``crops.png``.
"""

import csv
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aoc_core import artifacts, bop, classifier, render, report, store, tabletop

NAME = "validate"
VERSION = 1
PARAMS = ["validate"]
OUTPUTS = [
    "metrics.json",
    "predictions.csv",
    "confusion.png",
    "crops.png",
]  # what the runner checks before it publishes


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


def bucket_names(edges) -> list[str]:
    return [f"lt_{e:g}" for e in edges] + ["all"]


def bucket_metrics(truth, pred, amb, edges, n_classes) -> list[dict]:
    rows = []
    for name, sel in zip(bucket_names(edges), [amb < e for e in edges] + [np.ones(len(truth), bool)]):
        cm = np.zeros((n_classes, n_classes), int)
        np.add.at(cm, (truth[sel], pred[sel]), 1)
        rows.append(
            {
                "bucket": name,
                "n": int(sel.sum()),
                "accuracy": float((truth[sel] == pred[sel]).mean()) if sel.any() else None,
                "confusion": cm.tolist(),
            }
        )
    return rows


def run(ctx) -> dict:

    c = ctx.cfg.validate
    listing = artifacts.objects(ctx.inputs["classifier"])
    names = [o["name"] for o in listing]
    model_info = artifacts.model_info(ctx.inputs["classifier"])
    net = classifier.load_model(ctx.inputs["classifier"])[1]
    settings = render.settings_of(ctx.inputs["render"])
    split = Path(c.bop_split) if c.bop_split else ctx.inputs["record"] / "bop" / "test_classification"
    obj_ids = {int(k): v for k, v in c.obj_ids.items()} if c.obj_ids else {k + 1: n for k, n in enumerate(names)}
    unknown = sorted(set(obj_ids.values()) - set(names))
    if unknown:
        raise ValueError(f"validate.obj_ids names objects {unknown} that the group does not have ({names})")
    hulls = {i: artifacts.hull(ctx.inputs["cleanup"], n) for i, n in obj_ids.items()}
    detect = bop.known_pose_detector(hulls, settings.crop_scale)
    rank = {n: artifacts.rank(ctx.inputs["rank"], n) for n in names}
    rank = {n: (g["direction"][:], g["ambiguity"][:]) for n, g in rank.items()}
    crops, truth, amb, rows, found = [], [], [], [], []
    scenes = bop.scenes(split)
    ignored = {int(i) for i in (c.get("ignore_obj_ids") or [])}
    unmapped = sorted({a.obj_id for sc in scenes for anns in sc.gt.values() for a in anns} - set(obj_ids) - ignored)
    if unmapped:
        raise ValueError(
            f"{split}: frames annotate obj_id {unmapped}, which validate.obj_ids ({obj_ids}) does not "
            "map to an object; map them, or list them in validate.ignore_obj_ids to leave them out"
        )
    bar = tqdm(total=sum(len(s.im_ids) for s in scenes), desc="validate", unit="frame", disable=not ctx.progress)
    for sc in scenes:
        check = bool(c.detector) and (sc.folder / "depth").is_dir() and (sc.folder / "mask_visib").is_dir()
        for frame in sc.frames(depth=check):
            if check and len(frame.gt) == 1:
                found.append(detector_check(sc, frame))
            for j, ann in enumerate(frame.gt):
                if ann.obj_id in ignored:
                    continue
                if c.crop == "pose":
                    box = detect(frame, ann)
                elif c.crop == "mask":
                    box = bop.box_from_mask(np.asarray(_mask(sc, frame.im_id, j)), settings.crop_scale)
                else:
                    raise ValueError(f"validate.crop must be 'pose' or 'mask', got {c.crop!r}")
                name = obj_ids[ann.obj_id]
                dirs, ambiguity = rank[name]
                crops.append(bop.crop_square(frame.rgb, box, model_info["size"]))
                truth.append(names.index(name))
                amb.append(float(ambiguity[np.argmax(dirs @ bop.view_direction(ann.R_m2c, ann.t_m2c))]))
                rows.append({"scene": sc.folder.name, "im_id": frame.im_id, "object": name})
            bar.update(1)
    bar.close()
    if not crops:
        raise ValueError(f"{split}: no annotated object of the group ({sorted(obj_ids)}) in any frame")
    crops, truth, amb = np.stack(crops), np.array(truth), np.array(amb)
    probs = classifier.predict(net, crops)
    pred = probs.argmax(1)
    buckets = bucket_metrics(truth, pred, amb, list(c.buckets), len(names))
    share = np.bincount(pred, minlength=len(names)) / len(pred)
    metrics = {
        "classes": names,
        "buckets": buckets,
        "accuracy": {b["bucket"]: b["accuracy"] for b in buckets},
        "n": {b["bucket"]: b["n"] for b in buckets},
        "one_class_fraction": float(share.max()),
        "prediction_share": dict(zip(names, share.tolist())),
        "split": str(split),
        "crop": c.crop,
        "per_class_accuracy": {
            n: float((pred[truth == k] == k).mean()) if (truth == k).any() else None for k, n in enumerate(names)
        },
        "detector": detector_metrics(found),
    }
    store.write_json(ctx.out / "metrics.json", metrics)
    with open(ctx.out / "predictions.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "im_id", "object", "predicted", "confidence", "ambiguity"])
        for r, p, pr, a in zip(rows, pred, probs, amb):
            w.writerow([r["scene"], r["im_id"], r["object"], names[p], f"{pr[p]:.4f}", f"{a:.4f}"])
    report.confusion_figure(buckets, names, ctx.out / "confusion.png")
    crops_sheet(crops, truth, pred, probs, amb, names, ctx.out / "crops.png")
    return {k: metrics[k] for k in ("accuracy", "n", "one_class_fraction", "detector")}


def detector_check(sc: bop.BopScene, frame) -> tuple[float, float]:
    """The RGB-D tabletop detector (:mod:`aoc_core.tabletop`, what ``ActiveClassifier.step`` uses
    when no position is given) on one recorded frame: the IoU of its box with the visible mask's
    box, and the distance of its position from the object's centre (m); (0, inf) when it finds nothing."""
    from PIL import Image

    ann = frame.gt[0]
    f = tabletop.detect(
        frame.depth, frame.K, up=frame.R_w2c @ np.array([0.0, 0.0, 1.0]) if frame.R_w2c is not None else None
    )
    visible = np.asarray(Image.open(sc.mask_path(frame.im_id, 0))) > 0
    if f is None or not visible.any():
        return 0.0, float("inf")
    rows, cols = np.nonzero(visible)
    truth = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], float)
    lo, hi = np.maximum(f.box[:2], truth[:2]), np.minimum(f.box[2:], truth[2:])
    inter = np.prod(np.clip(hi - lo, 0, None))
    area = lambda b: np.prod(b[2:] - b[:2])
    return float(inter / (area(f.box) + area(truth) - inter)), float(np.linalg.norm(f.position_cam - ann.t_m2c))


def detector_metrics(found: list[tuple[float, float]]) -> dict | None:
    if not found:
        return None
    iou, err = np.array(found).T
    return {
        "n": len(found),
        "iou_ge_0.7": float(np.mean(iou >= 0.7)),
        "median_iou": float(np.median(iou)),
        "min_iou": float(iou.min()),
        "missed": int(np.sum(np.isinf(err))),
        "median_position_error_m": float(np.median(err)),
        "p90_position_error_m": float(np.percentile(err, 90)),
    }


def _mask(sc, im_id, j):
    from PIL import Image

    return Image.open(sc.mask_path(im_id, j)).convert("L")


def crops_sheet(crops, truth, pred, probs, amb, names, path, n: int = 10) -> None:
    """Rows: correct crops of low ambiguity, correct of high ambiguity, mistakes (most confident first)."""
    groups = [
        ("right, amb<0.5", (pred == truth) & (amb < 0.5)),
        ("right, amb>=0.5", (pred == truth) & (amb >= 0.5)),
        ("wrong", pred != truth),
    ]
    rows, labels, caps = [], [], []
    rng = np.random.default_rng(0)
    for label, sel in groups:
        idx = np.nonzero(sel)[0]
        if not len(idx):
            continue
        idx = (
            idx[np.argsort(-probs[idx, pred[idx]])][:n]
            if label == "wrong"
            else rng.choice(idx, min(n, len(idx)), replace=False)
        )
        rows.append([crops[i] for i in idx])
        labels.append(label)
        caps.append([f"{names[pred[i]][:7]} {amb[i]:.2f}" for i in idx])
    report.contact_sheet(rows, labels, caps, scale_to=96).save(path)
