"""Stage ``classifier``: ResNet-18 or MobileNetV2 (``classifier.arch``) fine-tuned (Lightning) on
the views the split keeps.

The kept views are re-rendered under ``classifier.light_variants`` random lights (besides the
clean render) and augmented like the AAE's inputs; classes are drawn equally often. A seeded
``classifier.val_fraction`` of the kept views, augmented once, gives the per-class validation
accuracy. Writes ``classifier.pt`` (ResNet state dict, ``weights_only`` safe), ``classifier.ckpt``
(Lightning), ``model.json`` (classes, input size), ``logs/`` (CSV) and ``inputs.png`` (augmented
training inputs with their labels). ``classifier.view_px`` renders its views finer than the render
stage's (a difference of a few pixels, such as small print); the run-time crops follow ``model.json``.
``classifier.twins`` draws twin sets instead of single views: every object at one pose, under one
light and one augmentation, so the only thing that tells them apart is their own difference.
"""

import numpy as np

from aoc_core.data import artifacts, report
from aoc_core.sim import render

# torch and Lightning are imported where the stage runs: the runner imports every stage to read
# its declarations, and a dry run or a cached stage should not pay ~10 s for them

NAME = "classifier"
VERSION = 1
PARAMS = ["classifier", "split.threshold", "seed"]  # the threshold it was trained up to, for its users
OUTPUTS = ["objects.json", "classifier.pt", "model.json", "inputs.png"]  # what the runner checks before it publishes
OPTIONAL = ["classifier.ckpt", "logs"]  # the Lightning checkpoint and CSV log of its training


def trains(params: dict) -> bool:
    """It trains in the runner's process: the runner ends its idle pool of workers first."""
    return True


def run(ctx) -> dict:
    from aoc_core.perception import classifier, classifier_training

    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.classifier
    listing = artifacts.objects(ctx.inputs["split"])
    names = [o["name"] for o in listing]
    settings = render.settings_of(ctx.inputs["render"])
    rgb, mask, labels, held, pose = classifier.training_views(
        ctx.inputs["render"],
        ctx.inputs["split"],
        ctx.inputs["cleanup"],
        listing,
        c,
        settings,
        ctx.cfg.seed,
        ctx.workers,
    )
    size = classifier.view_size(c, settings)
    module = classifier_training.classifier_from_config(c, len(names), size, ctx.cfg.seed)
    train = classifier.training_data(rgb[~held], mask[~held], labels[~held], pose[~held], c.get("twins", False))
    stats = classifier_training.train_classifier(
        module,
        train,
        ctx.work,
        ctx.out,
        c.max_steps,
        c.batch_size,
        ctx.cfg.seed,
        c.checkpoint_every,
        dict(ctx.trainer) if ctx.trainer else None,
        ctx.progress,
    )
    module.trainer.save_checkpoint(str(ctx.out / "classifier.ckpt"))
    classifier.save(module, ctx.out, names, size)
    artifacts.write_objects(ctx.out, listing)
    val = classifier.validation(module, rgb[held], mask[held], labels[held], names, ctx.cfg.seed)
    _inputs_sheet(module, train, names, ctx.out / "inputs.png", ctx.cfg.seed)
    twins = (
        {"twin_sets": len(train), "views_in_no_twin_set": int((~held).sum()) - train.table.size}
        if isinstance(train, classifier.TwinViews)
        else {}
    )
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {
        "train_views": int((~held).sum()),
        **twins,
        "val_views": int(held.sum()),
        "val": val,
    }


def _inputs_sheet(module, data, names, path, seed: int, n: int = 8) -> None:
    """Augmented training inputs, two rows of single views, or one row per object of twin sets."""
    import torch

    from aoc_core.perception import classifier

    torch.manual_seed(seed)
    twins = isinstance(data, classifier.TwinViews)
    count = min(n if twins else 2 * n, len(data))
    idx = np.random.default_rng(seed).choice(len(data), size=count, replace=False)
    batch = torch.utils.data.default_collate([data[int(i)] for i in idx])
    with torch.no_grad():
        x = module.make_input(batch).clamp(0, 1).permute(0, 2, 3, 1).numpy()
    x, y = (x * 255).astype(np.uint8), module.labels_of(batch).tolist()
    width = count if twins else n
    rows = [list(x[s : s + width]) for s in range(0, len(x), width)][: 4 if twins else 2]
    caps = [[names[y[i]] for i in range(r * width, r * width + len(row))] for r, row in enumerate(rows)]
    titles = ["twins" if twins else "inputs"] + [""] * (len(rows) - 1)
    report.contact_sheet(rows, titles, caps, scale_to=96).save(path)
