"""The group classifier: which group a view belongs to, when several object groups are in use.

The objects of different groups are not ambiguous with each other, so every view is used: a
classifier as in the ``classifier`` stage (a MobileNet at ``group_input_px``), trained with the
same recipe and augmentation on the rendered views of every group.

A step runs it on one crop, whatever the number of groups: the square of the largest bounding
sphere of all the groups' objects around the object's known position
(:func:`aoc_core.data.bop.sphere_box`). So each rendered view is first resampled into the crop a
step would take of that object from that pose (:func:`one_crop`): a small object sits small in
it, as it will on the robot.

A job outside the DAG (:func:`aoc_core.runner.pipeline.run_keyed` runs it, ``python -m
aoc.groups`` wires it): its inputs are the groups' ``render`` and ``cleanup`` folders, its key
covers their keys, the ``classifier`` config, ``group_input_px``, the seed and this code; an
interrupted training resumes from its last checkpoint. Writes ``classifier.pt``, ``model.json``
(``classes`` = the group names, ``crop`` = the radius and crop scale a step crops with),
``logs/`` and the per-group validation accuracy in the manifest. It trains for :func:`steps`.
"""

from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from aoc_core.data import artifacts, store

# the classifier (torch, Lightning) is imported where the job runs: a cached or refused run need not pay for it

NAME = "groups"
VERSION = 2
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
    (by default the classifier's own input side). Measured with one crop per group, 64 px told
    five groups apart worse than 128 px, so it is not the default."""
    c = params.classifier
    if c.arch == "mobilenet" and params.get("input_px"):
        c = OmegaConf.merge(c, {"mobilenet": {"input_px": int(params.input_px)}})
    return c


def inputs_of(renders: dict[str, Path], cleanups: dict[str, Path]) -> dict[str, Path]:
    """The job's input folders: ``<group>/render`` and ``<group>/cleanup`` of every group."""
    return {f"{g}/{stage}": p for g in renders for stage, p in (("render", renders[g]), ("cleanup", cleanups[g]))}


def group_names(inputs: dict[str, Path]) -> list[str]:
    return [k.rsplit("/", 1)[0] for k in inputs if k.endswith("/render")]


def radius(cleanup: Path) -> float:
    """The largest bounding sphere about the origin of a group's objects (what a step's first box frames)."""
    return max(
        float(np.linalg.norm(artifacts.hull(cleanup, o["name"]), axis=1).max()) for o in artifacts.objects(cleanup)
    )


SUPERSAMPLE = 4  # resampled at 4x the side, then area-averaged: a view shrunk into the crop as a crop_square would


def one_crop(rgb: np.ndarray, mask: np.ndarray, K: np.ndarray, distance: float, radius_m: float, crop_scale: float):
    """Rendered views ``rgb (N, V, S, S, 3)``, ``mask (N, V, S, S)`` with crop intrinsics ``K (N, 3, 3)``
    (the object at ``distance`` on the optical axis) resampled into the square that
    :func:`~aoc_core.data.bop.sphere_box` takes for a sphere of ``radius_m``: the crop a step
    takes of the same view on the robot. Outside the rendered crop is background (mask 0)."""
    import torch
    import torch.nn.functional as F

    from aoc_core.data import bop

    N, V, S = rgb.shape[0], rgb.shape[1], rgb.shape[2]
    # edge coordinates: a pixel u of the step's crop shows the point u / a + (c + 0.5) of the rendered one
    a = S * distance / (2 * K[:, 0, 0] * crop_scale * radius_m * bop.SPHERE_SHARE)
    theta = np.zeros((N, 2, 3), np.float32)
    theta[:, 0, 0] = theta[:, 1, 1] = 1 / a
    theta[:, :, 2] = 2 * (K[:, :2, 2] + 0.5) / S - 1
    grid = F.affine_grid(torch.from_numpy(theta), (N, 1, SUPERSAMPLE * S, SUPERSAMPLE * S), align_corners=False)
    grid = grid.repeat_interleave(V, 0)
    x = torch.from_numpy(rgb.reshape(N * V, S, S, 3)).permute(0, 3, 1, 2).float()
    m = torch.from_numpy(mask.reshape(N * V, 1, S, S)).float()
    x = F.avg_pool2d(F.grid_sample(x, grid, align_corners=False), SUPERSAMPLE)
    m = F.avg_pool2d(F.grid_sample(m, grid, align_corners=False), SUPERSAMPLE)
    out = x.round().clamp(0, 255).byte().permute(0, 2, 3, 1).reshape(N, V, S, S, 3).numpy()
    return out, (m[:, 0] >= 0.5).reshape(N, V, S, S).numpy()


def group_views(inputs: dict[str, Path]):
    """rgb ``(N, 1, S, S, 3)``, masks and group labels of every rendered view of every group, each
    resampled into the step's one crop (:func:`one_crop`); and that crop's ``{radius_m, crop_scale}``."""
    from aoc_core.sim import render

    names = group_names(inputs)
    r_max = max(radius(inputs[f"{g}/cleanup"]) for g in names)
    scales = {render.settings_of(inputs[f"{g}/render"]).crop_scale for g in names}
    if len(scales) > 1:
        raise ValueError(f"the groups' renders use different crop scales {sorted(scales)}; render them alike")
    crop_scale = scales.pop()
    rgbs, masks, labels, size = [], [], [], None
    for k, name in enumerate(names):
        path = inputs[f"{name}/render"]
        for obj in artifacts.objects(path):
            g = artifacts.views(path, obj["name"])
            rgb, mask = one_crop(
                g["rgb"][:][:, None], g["mask"][:][:, None], g["K"][:], g.attrs["distance_m"], r_max, crop_scale
            )
            rgbs.append(rgb)
            masks.append(mask)
            labels.append(np.full(len(rgb), k))
            size = rgb.shape[2] if size is None else size
            if rgb.shape[2] != size:
                raise ValueError(f"group {name!r} renders {rgb.shape[2]} px crops, the others {size} px")
    crop = {"radius_m": r_max, "crop_scale": crop_scale}
    return np.concatenate(rgbs), np.concatenate(masks), np.concatenate(labels), size, crop


def steps(classifier_steps: int, groups: int) -> int:
    """The group net's training steps: as many a group as the ``classifier`` stage gives an object
    of a two-object group. Measured at ten groups, the classifier's own 300 steps left it at
    0.56 to 0.72 of its training batches right at the end."""
    return int(round(classifier_steps * groups / 2))


def run(ctx) -> dict:
    """Train the group classifier on every rendered view of the groups ``ctx.inputs`` (their render folders)."""
    from aoc_core.perception import classifier, classifier_training

    names, c, seed = group_names(ctx.inputs), group_classifier_config(ctx.cfg), ctx.cfg.seed
    rgb, mask, labels, size, crop = group_views(ctx.inputs)
    rng = np.random.default_rng(seed)
    held = rng.random(len(labels)) < c.val_fraction
    module = classifier_training.classifier_from_config(c, len(names), size, seed)
    stats = classifier_training.train_classifier(
        module,
        classifier.LabelledViews(rgb[~held], mask[~held], labels[~held]),
        ctx.work,
        ctx.out,
        steps(c.max_steps, len(names)),
        c.batch_size,
        seed,
        c.checkpoint_every,
        ctx.trainer or {},
        ctx.progress,
    )
    val = classifier.validation(module, rgb[held], mask[held], labels[held], names, seed)["per_class"]
    classifier.save(module, ctx.out, names, size)
    store.write_json(ctx.out / artifacts.MODEL, artifacts.model_info(ctx.out) | {"crop": crop})
    print(f"[groups] validation accuracy per group {val}")
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {
        "val_per_group": val,
        "views": int(len(labels)),
    }
