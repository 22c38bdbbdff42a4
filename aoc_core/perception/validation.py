"""The single-view classifier on recorded frames, by the ambiguity of the true view.

Each annotated object of a BOP split is cropped from its known pose (``crop=pose``, the paper's
setting) or from its visible-mask box (``crop=mask``, a perfect detector); the ambiguity of the
view is the rank stage's label view of the true object nearest to the camera's direction. With
``detector``, the RGB-D tabletop detector (:mod:`aoc_core.perception.tabletop`, what
``ActiveClassifier.step`` uses when no position is given) is checked on every frame with a depth
image: the IoU of its box with the visible mask's box, and its position error.
"""

from dataclasses import dataclass, field

import numpy as np

from aoc_core.data import bop
from aoc_core.perception import ambiguity, tabletop


@dataclass
class Crops:
    """What the classifier is asked about: the crops, the true class and the true view's
    ambiguity of each, where each came from, and the detector's (IoU, position error) per frame."""

    crops: list = field(default_factory=list)
    truth: list = field(default_factory=list)
    ambiguity: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    found: list = field(default_factory=list)


def unmapped_ids(scenes, obj_ids: dict, ignored: set) -> list[int]:
    """The annotated obj_ids that neither name an object of the group nor are to be left out."""
    return sorted({a.obj_id for sc in scenes for anns in sc.gt.values() for a in anns} - set(obj_ids) - ignored)


def recorded_crops(
    scenes, obj_ids: dict, names: list, labels: dict, hulls: dict, c, size: int, crop_scale: float, bar=None, mapper=map
):
    """The :class:`Crops` of every annotated object in ``scenes`` (:class:`~aoc_core.data.bop.BopScene`),
    ``c`` the ``validate`` config (``crop``, ``detector``, ``ignore_obj_ids``), ``labels[name]`` the
    rank's ``(directions, ambiguity)``, ``hulls[obj_id]`` the cleaned hulls. ``mapper(fn, units)``:
    how the scenes are computed, e.g. in several processes (the result is the same: each scene's
    crops depend on that scene alone, and they are put together in the scenes' order)."""
    if c.crop not in ("pose", "mask"):
        raise ValueError(f"validate.crop must be 'pose' or 'mask', got {c.crop!r}")
    job = {
        "obj_ids": dict(obj_ids),
        "names": list(names),
        "labels": labels,
        "hulls": hulls,
        "crop": c.crop,
        "detector": bool(c.detector),
        "ignored": sorted(int(i) for i in (c.get("ignore_obj_ids") or [])),
        "size": size,
        "crop_scale": crop_scale,
    }
    out = Crops()
    for sc, part in zip(scenes, mapper(scene_crops, [job | {"folder": str(sc.folder)} for sc in scenes])):
        for key in ("crops", "truth", "ambiguity", "rows", "found"):
            getattr(out, key).extend(getattr(part, key))
        if bar is not None:
            bar.update(len(sc.im_ids))
    return out


def scene_crops(unit: dict) -> Crops:
    """The :class:`Crops` of one scene folder (a unit of :func:`recorded_crops`, plain data)."""
    from pathlib import Path

    sc = bop.BopScene(Path(unit["folder"]))
    detect = bop.known_pose_detector(unit["hulls"], unit["crop_scale"])
    names, obj_ids, labels = unit["names"], unit["obj_ids"], unit["labels"]
    out = Crops()
    check = unit["detector"] and (sc.folder / "depth").is_dir() and (sc.folder / "mask_visib").is_dir()
    for frame in sc.frames(depth=check):
        if check and len(frame.gt) == 1:
            out.found.append(detector_check(sc, frame))
        for j, ann in enumerate(frame.gt):
            if ann.obj_id in unit["ignored"]:
                continue
            if unit["crop"] == "pose":
                box = detect(frame, ann)
            else:
                box = bop.box_from_mask(np.asarray(_mask(sc, frame.im_id, j)), unit["crop_scale"])
            name = obj_ids[ann.obj_id]
            out.crops.append(bop.crop_square(frame.rgb, box, unit["size"]))
            out.truth.append(names.index(name))
            true_view = bop.view_direction(ann.R_m2c, ann.t_m2c)
            out.ambiguity.append(float(ambiguity.view_ambiguity(*labels[name], true_view)))
            out.rows.append({"scene": sc.folder.name, "im_id": frame.im_id, "object": name})
    return out


def bucket_names(edges) -> list[str]:
    return [f"lt_{e:g}" for e in edges] + ["all"]


def bucket_metrics(truth, pred, amb, edges, n_classes) -> list[dict]:
    """Accuracy and confusion matrix over the views below each ambiguity edge, and over all."""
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


def summary(truth, pred, amb, names, edges) -> dict:
    """The metrics of one validation: per bucket, per class, and how much one class takes."""
    buckets = bucket_metrics(truth, pred, amb, edges, len(names))
    share = np.bincount(pred, minlength=len(names)) / len(pred)
    return {
        "classes": names,
        "buckets": buckets,
        "accuracy": {b["bucket"]: b["accuracy"] for b in buckets},
        "n": {b["bucket"]: b["n"] for b in buckets},
        "one_class_fraction": float(share.max()),
        "prediction_share": dict(zip(names, share.tolist())),
        "per_class_accuracy": {
            n: float((pred[truth == k] == k).mean()) if (truth == k).any() else None for k, n in enumerate(names)
        },
    }


def detector_check(sc: bop.BopScene, frame) -> tuple[float, float]:
    """The tabletop detector on one recorded frame: the IoU of its box with the visible mask's
    box, and the distance of its position from the object's centre (m); (0, inf) when it finds nothing."""
    ann = frame.gt[0]
    up = frame.R_w2c @ np.array([0.0, 0.0, 1.0]) if frame.R_w2c is not None else None
    f = tabletop.detect(frame.depth, frame.K, up=up)
    from PIL import Image

    visible = np.asarray(Image.open(sc.mask_path(frame.im_id, 0))) > 0
    if f is None or not visible.any():
        return 0.0, float("inf")
    rows, cols = np.nonzero(visible)
    truth = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], float)
    return box_iou(f.box, truth), float(np.linalg.norm(f.position_cam - ann.t_m2c))


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boxes ``(x0, y0, x1, y1)``."""
    inter = np.prod(np.clip(np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2]), 0, None))
    return float(inter / (np.prod(a[2:] - a[:2]) + np.prod(b[2:] - b[:2]) - inter))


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
