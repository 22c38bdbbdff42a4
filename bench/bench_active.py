"""Classifier training speed, inference step latency, and the wall time of every stage.

Needs the group's artifacts up to ``active`` (built if missing, with the chosen preset). Trains
the classifier for ``--steps`` batches on the split's views to measure images/s, times
``ActiveClassifier.step`` on recorded frames (median of ``--frames``), and reads every stage's
wall time from its manifest. Prints figures; asserts nothing.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from aoc_core import backgrounds, bop, classifier, inference, nbv, render, store
from aoc_core.pipeline import Context, run_pipeline
from bench.common import ROOT, config, record
from stages import classifier as classifier_stage


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", default="foodboxes")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    cfg = config(f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}")
    out = {o.stage: o for o in run_pipeline(cfg, ROOT / "pipeline.yaml", target="active", progress=True, trainer=dict(cfg.trainer))}

    # classifier training images/s: a short real training on the split's views
    c = cfg.classifier
    listing = json.loads((out["split"].path / "objects.json").read_text())
    settings = render.settings_of(out["render"].path)
    with tempfile.TemporaryDirectory() as tmp:
        ctx = Context("classifier", args.group, cfg, {k: out[k].path for k in ("cleanup", "render", "split")}, Path(tmp), progress=False)
        rgb, mask, labels, _ = classifier_stage.training_views(ctx, c, settings, listing)
        bank = backgrounds.background_bank(c.backgrounds, settings.size, cfg.seed, c.get("background_folder"))
        module = classifier.ClassifierModule(len(listing), lr=c.lr, augment=dict(c.augment), backgrounds=bank, size=settings.size)
        stats = classifier.train(module, classifier.LabelledViews(rgb, mask, labels), Path(tmp) / "work", Path(tmp), args.steps,
                                 c.batch_size, cfg.seed, 10**9, dict(cfg.trainer), progress=False)

    # inference step latency on recorded active frames
    clf = inference.ActiveClassifier.from_artifacts({k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")},
                                                    threshold=cfg.active.threshold, top_k=cfg.active.top_k)
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    cands = nbv.Candidates.from_scene(sc)
    times = []
    for i in sc.im_ids[:args.frames]:
        f = sc.frame(i)
        position = f.object_position()
        t0 = time.perf_counter()
        clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, position, cands)
        times.append(time.perf_counter() - t0)
    step_ms = 1000 * float(np.median(times[1:] if len(times) > 1 else times))

    walls = {name: store.read_manifest(o.path)["wall_s"] for name, o in out.items()}
    print(f"active benchmark: group {args.group}, preset {args.preset}")
    print(f"classifier training: {stats['images_per_s']:.1f} images/s ({args.steps} steps of {c.batch_size}, ResNet-18 at {settings.size} px)")
    print(f"inference step: {step_ms:.1f} ms median over {len(times)} recorded frames ({len(cands)} candidates, top-{cfg.active.top_k})")
    print(f"{'stage':<14}{'wall s':>9}")
    for name, w in walls.items():
        print(f"{name:<14}{w:>9.1f}")
    print(f"{'total':<14}{sum(walls.values()):>9.1f}")
    record({"classifier_train_img_per_s": round(stats["images_per_s"], 1), "inference_step_ms": round(step_ms, 1),
            "stage_wall_s": {k: round(v, 1) for k, v in walls.items()}})


if __name__ == "__main__":
    main()
