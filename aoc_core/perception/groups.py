"""The group classifier: which group a view belongs to, when several object groups are in use.

The objects of different groups are not ambiguous with each other, so every view is used: a
classifier as in the ``classifier`` stage (a MobileNet at ``group_input_px``), trained with the
same recipe and augmentation on the rendered views of every group. A job outside the DAG
(:func:`aoc_core.runner.pipeline.run_keyed` runs it, ``python -m aoc.groups`` wires it): its
inputs are the groups' ``render`` folders, its key covers their keys, the ``classifier`` config,
``group_input_px``, the seed and this code; an interrupted training
resumes from its last checkpoint. Writes ``classifier.pt``, ``model.json`` (``classes`` = the group
names), ``logs/`` and the per-group validation accuracy in the manifest.
"""

from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from aoc_core.data import artifacts

# the classifier (torch, Lightning) is imported where the job runs: a cached or refused run need not pay for it

NAME = "groups"
VERSION = 1
OUTPUTS = ["classifier.pt", "model.json"]  # what the runner checks before it publishes
OPTIONAL = ["classifier.ckpt", "logs"]  # the Lightning checkpoint and CSV log of its training


def params_of(cfg: DictConfig) -> dict:
    return {
        "classifier": OmegaConf.to_container(cfg.classifier, resolve=True),
        "input_px": cfg.get("group_input_px") or cfg.classifier.mobilenet.input_px,
        "seed": cfg.seed,
    }


def group_classifier_config(params: DictConfig) -> DictConfig:
    """The ``classifier`` config the group net is trained with: a MobileNet at ``group_input_px``
    (by default the classifier's own input side). A step runs it on one crop per group, so a
    smaller side is a cheaper step with many groups; measured, 64 px told five groups apart worse
    than 128 px, so it is not the default."""
    c = params.classifier
    if c.arch == "mobilenet" and params.get("input_px"):
        c = OmegaConf.merge(c, {"mobilenet": {"input_px": int(params.input_px)}})
    return c


def group_views(paths: dict[str, Path]):
    """rgb ``(N, 1, S, S, 3)``, masks and group labels of every rendered view of every group."""
    rgbs, masks, labels, size = [], [], [], None
    for k, (name, path) in enumerate(paths.items()):
        for obj in artifacts.objects(path):
            g = artifacts.views(path, obj["name"])
            rgbs.append(g["rgb"][:][:, None])
            masks.append(g["mask"][:][:, None])
            labels.append(np.full(len(rgbs[-1]), k))
            size = rgbs[-1].shape[2] if size is None else size
            if rgbs[-1].shape[2] != size:
                raise ValueError(f"group {name!r} renders {rgbs[-1].shape[2]} px crops, the others {size} px")
    return np.concatenate(rgbs), np.concatenate(masks), np.concatenate(labels), size


def run(ctx) -> dict:
    """Train the group classifier on every rendered view of the groups ``ctx.inputs`` (their render folders)."""
    from aoc_core.perception import classifier, classifier_training

    names, c, seed = list(ctx.inputs), group_classifier_config(ctx.cfg), ctx.cfg.seed
    rgb, mask, labels, size = group_views(ctx.inputs)
    rng = np.random.default_rng(seed)
    held = rng.random(len(labels)) < c.val_fraction
    module = classifier_training.classifier_from_config(c, len(names), size, seed)
    stats = classifier_training.train_classifier(
        module,
        classifier.LabelledViews(rgb[~held], mask[~held], labels[~held]),
        ctx.work,
        ctx.out,
        c.max_steps,
        c.batch_size,
        seed,
        c.checkpoint_every,
        ctx.trainer or {},
        ctx.progress,
    )
    val = classifier.validation(module, rgb[held], mask[held], labels[held], names, seed)["per_class"]
    classifier.save(module, ctx.out, names, size)
    print(f"[groups] validation accuracy per group {val}")
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {
        "val_per_group": val,
        "views": int(len(labels)),
    }
