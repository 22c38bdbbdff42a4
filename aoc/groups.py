"""The group classifier: ``python -m aoc.groups 'groups=[foodboxes,bottles]' preset=cpu``.

When several object groups are in use, a standard classifier first tells which group a view
belongs to (the objects of different groups are not ambiguous with each other, so every view is
used). ResNet-18 as in the ``classifier`` stage, trained on the rendered views of every group
(their ``render`` artifacts must exist: ``make render GROUP=<name>``), with the same
augmentation. Written to ``<artifacts>/_groups/<key>/``: ``classifier.pt``, ``model.json``
(``classes`` = the group names), ``logs/`` and the per-group validation accuracy in the manifest.
It runs as a stage outside the DAG (:func:`aoc_core.pipeline.run_keyed`): the key covers the
groups' render keys, the ``classifier`` config, the seed and this code; an interrupted training
resumes from its last checkpoint.
"""

import sys
from pathlib import Path

import numpy as np
from omegaconf import DictConfig, OmegaConf

from aoc.app import active_classifier, artifact_paths, cli, compose
from aoc_core import artifacts, classifier, render
from aoc_core.pipeline import run_keyed

NAME = "groups"
VERSION = 1
OUTPUTS = ["classifier.pt", "model.json"]  # what the runner checks before it publishes


def render_paths(names: list[str], preset: str, overrides: list[str]) -> dict[str, tuple[Path, bool]]:
    """The render artifact of every group under the same preset and overrides, and whether it is complete."""
    return {n: artifact_paths(n, preset, "render", overrides)["render"] for n in names}


def params_of(cfg: DictConfig) -> dict:
    return {"classifier": OmegaConf.to_container(cfg.classifier, resolve=True), "seed": cfg.seed}


def _run(cfg: DictConfig, paths: dict[str, Path], dry_run: bool = False, echo=print):
    return run_keyed(
        sys.modules[__name__],
        params_of(cfg),
        paths,
        Path(cfg.artifacts_dir) / "_groups",
        "+".join(paths),
        dry_run=dry_run,
        progress=cfg.progress,
        gl_platform=cfg.gl_platform,
        trainer=OmegaConf.to_container(cfg.trainer),
        echo=echo,
    )


def locate(names: list[str], preset: str, overrides: list[str]) -> tuple[Path, bool]:
    """The group classifier's folder for ``names`` under ``preset`` and Hydra ``overrides``, and
    whether it is complete (runs nothing)."""
    cfg = compose(names[0], preset, overrides)
    outcome = _run(
        cfg, {n: p for n, (p, _) in render_paths(names, preset, overrides).items()}, dry_run=True, echo=lambda *a: None
    )
    return outcome.path, outcome.status == "skipped"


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


def grouped_active_classifier(groups: list[str], preset: str = "cpu", overrides: tuple[str, ...] = (), **options):
    """The :class:`~aoc_core.grouped.GroupedActiveClassifier` of ``make groups GROUPS=<a,b>`` and
    of ``make classifier`` of every group (found by their cache keys; nothing is run)."""
    from aoc_core.grouped import GroupedActiveClassifier

    path, done = locate(groups, preset, list(overrides))
    if not done:
        raise FileNotFoundError(
            f"no complete group classifier for {groups} preset={preset} {list(overrides)}; "
            f"run `make groups GROUPS={','.join(groups)} PRESET={preset}` first"
        )
    members = {g: active_classifier(g, preset, overrides, **options) for g in groups}
    return GroupedActiveClassifier.from_artifacts(path, members)


def run(ctx) -> dict:
    """Train the group classifier on every rendered view of the groups ``ctx.inputs`` (their render folders)."""
    names, c, seed = list(ctx.inputs), ctx.cfg.classifier, ctx.cfg.seed
    rgb, mask, labels, size = group_views(ctx.inputs)
    rng = np.random.default_rng(seed)
    held = rng.random(len(labels)) < c.val_fraction
    module = classifier.module_from_config(c, len(names), size, seed)
    stats = classifier.train(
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


@cli
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    OmegaConf.set_struct(cfg, False)
    names = list(cfg.get("groups") or [])
    if len(names) < 2:
        print("error: name two or more groups: 'groups=[foodboxes,bottles]'", file=sys.stderr)
        sys.exit(1)
    preset = HydraConfig.get().runtime.choices["preset"]
    overrides = [
        o for o in HydraConfig.get().overrides.task if o.split("=")[0].lstrip("+~") not in ("groups", "preset", "group")
    ]
    render.choose_gl_platform(cfg.gl_platform)
    paths = render_paths(names, preset, overrides)
    for name, (_path, done) in paths.items():
        if not done:
            print(
                f"error: group {name!r} has no render artifact for preset {preset!r}; "
                f"run `make render GROUP={name} PRESET={preset}` first",
                file=sys.stderr,
            )
            sys.exit(1)
    _run(cfg, {n: p for n, (p, _) in paths.items()})


if __name__ == "__main__":
    main()
