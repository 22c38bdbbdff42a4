"""Stage ``classifier``: ResNet-18 or MobileNetV2 (``classifier.arch``) fine-tuned (Lightning) on
the views the split keeps.

The kept views are re-rendered under ``classifier.light_variants`` random lights (besides the
clean render) and augmented like the AAE's inputs; classes are drawn equally often. A seeded
``classifier.val_fraction`` of the kept views, augmented once, gives the per-class validation
accuracy. Writes ``classifier.pt`` (ResNet state dict, ``weights_only`` safe), ``classifier.ckpt``
(Lightning), ``model.json`` (classes, input size), ``logs/`` (CSV) and ``inputs.png`` (augmented
training inputs with their labels).
"""

import numpy as np
import torch

from aoc_core import artifacts, backgrounds, classifier, render, report, store

NAME = "classifier"
VERSION = 1
PARAMS = ["classifier", "seed"]
OUTPUTS = ["objects.json", "classifier.pt", "model.json", "inputs.png"]  # what the runner checks before it publishes


def training_views(ctx, c, settings, listing):
    """rgb ``(N, 1 + light_variants, S, S, 3)``, masks, labels and held-out flags of the kept views."""
    rgbs, masks, labels, held = [], [], [], []
    rng = np.random.default_rng(ctx.cfg.seed)
    for k, obj in enumerate(listing):
        views = store.open_zarr(ctx.inputs["render"] / obj["name"] / "views.zarr")
        index = store.open_zarr(ctx.inputs["split"] / obj["name"] / "split.zarr")["index"][:]
        R = views["R"][:][index]
        rgb, mask = (
            [views["rgb"].get_orthogonal_selection((index,))],
            [views["mask"].get_orthogonal_selection((index,))],
        )
        for v in range(c.light_variants):
            lights = render.random_lights(
                len(R),
                seed=ctx.cfg.seed * 1000 + k * 100 + v + 50,
                intensity=tuple(c.light_intensity),
                max_tilt_deg=c.light_max_tilt_deg,
            )
            parts = list(
                render.render_views(
                    ctx.inputs["cleanup"] / obj["name"] / "mesh.obj", None, settings, R, ctx.workers, 256, lights
                )
            )
            rgb.append(np.concatenate([p["rgb"] for p in parts]))
            mask.append(np.concatenate([p["mask"] for p in parts]))
        rgbs.append(np.stack(rgb, 1))
        masks.append(np.stack(mask, 1))
        labels.append(np.full(len(R), k))
        n_val = int(round(c.val_fraction * len(R))) if len(R) > 1 else 0
        flag = np.zeros(len(R), bool)
        flag[rng.choice(len(R), size=n_val, replace=False)] = True
        held.append(flag)
    return np.concatenate(rgbs), np.concatenate(masks), np.concatenate(labels), np.concatenate(held)


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.classifier
    listing = artifacts.objects(ctx.inputs["split"])
    names = [o["name"] for o in listing]
    settings = render.settings_of(ctx.inputs["render"])
    rgb, mask, labels, held = training_views(ctx, c, settings, listing)
    bank = backgrounds.background_bank(c.backgrounds, settings.size, ctx.cfg.seed, c.get("background_folder"))
    torch.manual_seed(ctx.cfg.seed)
    module = classifier.ClassifierModule(
        len(names),
        lr=c.lr,
        weight_decay=c.weight_decay,
        weights_path=c.weights,
        augment=dict(c.augment),
        backgrounds=bank,
        size=settings.size,
        arch=c.arch,
        mobilenet=dict(c.mobilenet),
    )
    train = classifier.LabelledViews(rgb[~held], mask[~held], labels[~held])
    stats = classifier.train(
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
    classifier.save(module, ctx.out, names, settings.size)
    store.write_json(ctx.out / "objects.json", listing)
    val = validation(module, rgb[held], mask[held], labels[held], names, ctx.cfg.seed)
    _inputs_sheet(module, train, names, ctx.out / "inputs.png", ctx.cfg.seed)
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {
        "train_views": int((~held).sum()),
        "val_views": int(held.sum()),
        "val": val,
    }


@torch.no_grad()
def validation(module, rgb, mask, labels, names, seed: int) -> dict:
    """Per-class accuracy on the held-out views, each augmented once (seeded)."""
    if len(labels) == 0:
        return {"accuracy": None, "per_class": {}}
    torch.manual_seed(seed + 1)
    x = torch.from_numpy(rgb[:, 0]).permute(0, 3, 1, 2).float() / 255.0
    aug = (module.augment(x, torch.from_numpy(mask[:, 0])) * 255).round().byte().permute(0, 2, 3, 1).numpy()
    pred = classifier.predict(module.model, aug).argmax(1)
    per = {n: float((pred[labels == k] == k).mean()) if (labels == k).any() else None for k, n in enumerate(names)}
    return {"accuracy": float((pred == labels).mean()), "per_class": per}


@torch.no_grad()
def _inputs_sheet(module, data, names, path, seed: int, n: int = 8) -> None:
    torch.manual_seed(seed)
    idx = np.random.default_rng(seed).choice(len(data), size=min(2 * n, len(data)), replace=False)
    batch = torch.utils.data.default_collate([data[int(i)] for i in idx])
    x = (module.make_input(batch).clamp(0, 1).permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
    rows = [list(x[:n]), list(x[n : 2 * n])]
    caps = [[names[int(batch["label"][i])] for i in range(r * n, min((r + 1) * n, len(x)))] for r in range(2)]
    rows = [r for r in rows if r]
    report.contact_sheet(rows, ["inputs", ""][: len(rows)], caps[: len(rows)], scale_to=96).save(path)
