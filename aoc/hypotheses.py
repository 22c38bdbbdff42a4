"""How good the orientation hypotheses are on the recordings: ``python -m aoc.hypotheses
group=<name> [preset=...] [hypotheses.every=3]`` (``make hypotheses GROUP=...``).

On the recorded ``test_active`` frames (every ``hypotheses.every``-th), the artifacts the
``active`` stage would use (found by their cache keys; nothing is run) give every frame its
hypotheses, as in :class:`aoc_core.active.inference.ActiveClassifier`. Printed per object of the true
class: the median angle between the true rotation and the best hypothesis of its own codebook,
the median of the best of its ``k`` best for each ``hypotheses.ks``, and the median angle of the
model's z axis under the best hypothesis (the axis of a revolved object such as ``bottles``: a
small axis error with a large total one is a turn about that axis). Then, for each k, how the
view's estimated ambiguity (mean over the k best hypotheses of every object, the inference rule)
follows its true one (the ambiguity of the true view; Spearman) and how often each side of
``active.threshold`` is estimated right. And per object the crop's box (``active.box_pass``)
against the training crop's, the hull's box under the true pose: their mean IoU and the share of
frames under 0.8.
"""

import json
import sys
from pathlib import Path

import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from aoc.app import ROOT, cli
from aoc_core.active import inference
from aoc_core.data import artifacts, bop
from aoc_core.perception import ambiguity
from aoc_core.perception.validation import box_iou
from aoc_core.sim import geometry, render


def measure(
    clf: inference.ActiveClassifier,
    bop_root,
    ks=(1, 3, 10),
    every: int = 3,
    threshold: float = 0.4,
    progress: bool = False,
) -> dict:
    """The figures the module docstring lists, for the ``ActiveClassifier`` ``clf`` (its ``top_k``
    is raised to ``max(ks)``) on the recordings under ``bop_root``; ``per_view``: each frame's true
    and estimated ambiguities."""
    from scipy.stats import spearmanr

    ks = sorted(int(k) for k in ks)
    clf.top_k, clf.memory = ks[-1], False
    scenes = json.loads((Path(bop_root) / artifacts.SCENES).read_text())["active"]
    per_obj = {n: {"total": [], "axis": [], **{f"best_of_{k}": [] for k in ks}} for n in clf.names}
    boxes = {n: [] for n in clf.names}
    views = []
    for sid, info in tqdm(list(scenes.items()), desc="hypotheses", unit="scene", disable=not progress):
        sc = bop.BopScene(bop.scene_folder(bop_root, "test_active", sid))
        obj = info["object"]
        for i in sc.im_ids[::every]:
            f = sc.frame(i)
            position = f.object_position()
            clf.reset()
            obs = clf.observe(f.rgb, f.K, f.R_w2c, f.t_w2c, position)
            R_true = f.gt[0].R_m2c
            truth = clf.hull_box(obj, f.K, R_true, f.gt[0].t_m2c)  # the training crop's box
            boxes[obj].append(box_iou(clf.last_box, truth))
            by_obj = {n: [h for h in obs["hypotheses"] if h[0] == n] for n in clf.names}  # ks[-1] each, best first
            errors = geometry.rotation_angle_deg(np.stack([R for _, R, _ in by_obj[obj]]), R_true)
            d = per_obj[obj]
            d["total"].append(float(errors[0]))
            d["axis"].append(float(np.degrees(np.arccos(np.clip(by_obj[obj][0][1][:, 2] @ R_true[:, 2], -1.0, 1.0)))))
            for k in ks:
                d[f"best_of_{k}"].append(float(errors[:k].min()))
            true_view = bop.view_direction(R_true, f.gt[0].t_m2c)
            true = ambiguity.view_ambiguity(*clf.labels[clf.names.index(obj)], true_view)
            views.append(
                {
                    "scene": int(sid),
                    "im_id": int(i),
                    "object": obj,
                    "true": float(true),
                    "estimated": {
                        k: clf.view_ambiguity(
                            [h for hs in by_obj.values() for h in hs[:k]], obs["R_c2w"], obs["centre"], position
                        )
                        for k in ks
                    },
                }
            )
    if not views:
        raise ValueError(f"no recorded active frame under {bop_root}")
    t = np.array([v["true"] for v in views])
    out = {
        "views": len(t),
        "truly_unambiguous": int((t < threshold).sum()),
        "threshold": threshold,
        "per_view": views,
        "objects": {
            n: {
                "views": len(d["total"]),
                **{f"median_{m}_deg": float(np.median(v)) for m, v in d.items()},
                "mean_box_iou": float(np.mean(boxes[n])),
                "box_iou_below_0.8": float(np.mean(np.array(boxes[n]) < 0.8)),
            }
            for n, d in per_obj.items()
            if d["total"]
        },
        "estimate": {},
    }
    for k in ks:
        e = np.array([v["estimated"][k] for v in views])
        out["estimate"][k] = {
            "spearman": float(spearmanr(e, t)[0]) if np.ptp(e) > 0 and np.ptp(t) > 0 else float("nan"),
            "below_when_below": float((e[t < threshold] < threshold).mean()) if (t < threshold).any() else float("nan"),
            "above_when_above": float((e[t >= threshold] >= threshold).mean())
            if (t >= threshold).any()
            else float("nan"),
        }
    return out


def table(res: dict, ks) -> str:
    lines = [
        f"{res['views']} recorded views, {res['truly_unambiguous']} truly below {res['threshold']}",
        "object | views | best hypothesis (deg) | "
        + " | ".join(f"best of {k}" for k in ks)
        + " | z axis (deg) | crop box IoU | IoU < 0.8",
    ]
    for n, d in res["objects"].items():
        lines.append(
            f"{n} | {d['views']} | {d['median_total_deg']:.1f} | "
            + " | ".join(f"{d[f'median_best_of_{k}_deg']:.1f}" for k in ks)
            + f" | {d['median_axis_deg']:.1f} | {d['mean_box_iou']:.3f} | {d['box_iou_below_0.8']:.3f}"
        )
    lines.append("k | Spearman (estimated vs true ambiguity) | estimated below when truly below | above when above")
    for k, e in res["estimate"].items():
        lines.append(f"{k} | {e['spearman']:.3f} | {e['below_when_below']:.2f} | {e['above_when_above']:.2f}")
    return "\n".join(lines)


@cli
def main(cfg: DictConfig) -> None:
    from aoc_core.runner.pipeline import run_pipeline

    ks, every = list(cfg.hypotheses.ks), int(cfg.hypotheses.every)
    out = {
        o.stage: o
        for o in run_pipeline(cfg, ROOT / "pipeline.yaml", target="active", dry_run=True, echo=lambda *a: None)
    }
    need = ["cleanup", "render", "encoder", "codebook", "rank", "classifier", "record"]
    missing = [s for s in need if out[s].status != "skipped"]
    if missing:
        print(
            f"error: no complete artifact of {missing} with this config; run "
            f"`make active GROUP={cfg.group.name} PRESET=...` (or those stages) first",
            file=sys.stderr,
        )
        sys.exit(1)
    render.choose_gl_platform(cfg.gl_platform)
    clf = inference.ActiveClassifier.from_artifacts({s: out[s].path for s in need}, box_pass=cfg.active.box_pass)
    res = measure(clf, out["record"].path / "bop", ks, every, float(cfg.active.threshold), progress=cfg.progress)
    print(table(res, ks))


if __name__ == "__main__":
    main()
