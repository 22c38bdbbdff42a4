"""Stage ``classifier``: ResNet-18 or MobileNetV2 (``classifier.arch``) fine-tuned (Lightning) on
the views the split keeps.

The kept views are re-rendered under ``classifier.light_variants`` random lights (besides the
clean render) and augmented like the AAE's inputs; classes are drawn equally often. A seeded
``classifier.val_fraction`` of the kept views, augmented once, gives the per-class validation
accuracy. Writes ``classifier.pt`` (ResNet state dict, ``weights_only`` safe), ``classifier.ckpt``
(Lightning), ``model.json`` (classes, input size), ``logs/`` (CSV) and ``inputs.png`` (augmented
training inputs with their labels). ``classifier.view_px`` renders its views finer than the render
stage's (a difference of a few pixels, such as small print); the run-time crops follow ``model.json``.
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


def run(ctx) -> dict:
    from aoc_core.perception import classifier, training

    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.classifier
    listing = artifacts.objects(ctx.inputs["split"])
    names = [o["name"] for o in listing]
    settings = render.settings_of(ctx.inputs["render"])
    rgb, mask, labels, held = classifier.training_views(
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
    module = training.classifier_from_config(c, len(names), size, ctx.cfg.seed)
    train = classifier.LabelledViews(rgb[~held], mask[~held], labels[~held])
    stats = training.train_classifier(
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
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {
        "train_views": int((~held).sum()),
        "val_views": int(held.sum()),
        "val": val,
    }


def _inputs_sheet(module, data, names, path, seed: int, n: int = 8) -> None:
    import torch

    torch.manual_seed(seed)
    idx = np.random.default_rng(seed).choice(len(data), size=min(2 * n, len(data)), replace=False)
    batch = torch.utils.data.default_collate([data[int(i)] for i in idx])
    with torch.no_grad():
        x = module.make_input(batch).clamp(0, 1).permute(0, 2, 3, 1).numpy()
    x = (x * 255).astype(np.uint8)
    rows = [list(x[:n]), list(x[n : 2 * n])]
    caps = [[names[int(batch["label"][i])] for i in range(r * n, min((r + 1) * n, len(x)))] for r in range(2)]
    rows = [r for r in rows if r]
    report.contact_sheet(rows, ["inputs", ""][: len(rows)], caps[: len(rows)], scale_to=96).save(path)
