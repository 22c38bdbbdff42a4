"""The group classifier: ``python -m aoc.groups 'groups=[foodboxes,bottles]' preset=cpu``.

When several object groups are in use, a standard classifier first tells which group a view
belongs to (the objects of different groups are not ambiguous with each other, so every view is
used). ResNet-18 as in the ``classifier`` stage, trained on the rendered views of every group
(their ``render`` artifacts must exist: ``make render GROUP=<name>``), with the same
augmentation. Written to ``<artifacts>/_groups/<key>/``: ``classifier.pt``, ``model.json``
(``classes`` = the group names), ``logs/`` and the per-group validation accuracy in the manifest.
The key covers the groups' render keys and the ``classifier`` config.
"""

import sys
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from aoc_core import artifacts, backgrounds, classifier, render, store
from aoc_core.cachekey import code_digest
from stages import classifier as classifier_stage
from aoc.app import active_classifier, artifact_paths, cli, compose


def render_paths(names: list[str], preset: str, overrides: list[str]) -> dict[str, tuple[Path, bool]]:
    """The render artifact of every group under the same preset and overrides, and whether it is complete."""
    return {n: artifact_paths(n, preset, "render", overrides)["render"] for n in names}


def artifact_key(cfg: DictConfig, render_keys: dict[str, str]) -> str:
    params = OmegaConf.to_container(cfg.classifier, resolve=True)
    return store.digest({"groups": render_keys, "classifier": params, "seed": cfg.seed, "code": code_digest("aoc.groups")})[:16]  # by name: also right when run as __main__


def locate(names: list[str], preset: str, overrides: list[str]) -> tuple[Path, bool]:
    """The group classifier's folder for ``names`` under ``preset`` and Hydra ``overrides``, and
    whether it is complete (runs nothing)."""
    cfg = compose(names[0], preset, overrides)
    keys = {n: p.name for n, (p, _) in render_paths(names, preset, overrides).items()}
    final = Path(cfg.artifacts_dir) / "_groups" / artifact_key(cfg, keys)
    return final, store.is_complete(final)


def group_views(paths: dict[str, Path]):
    """rgb ``(N, 1, S, S, 3)``, masks and group labels of every rendered view of every group."""
    rgbs, masks, labels, size = [], [], [], None
    for k, (name, path) in enumerate(paths.items()):
        for obj in artifacts.objects(path):
            g = store.open_zarr(path / obj["name"] / "views.zarr")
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
        raise FileNotFoundError(f"no complete group classifier for {groups} preset={preset} {list(overrides)}; "
                                f"run `make groups GROUPS={','.join(groups)} PRESET={preset}` first")
    members = {g: active_classifier(g, preset, overrides, **options) for g in groups}
    return GroupedActiveClassifier.from_artifacts(path, members)


@cli
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    OmegaConf.set_struct(cfg, False)
    names = list(cfg.get("groups") or [])
    if len(names) < 2:
        print("error: name two or more groups: 'groups=[foodboxes,bottles]'", file=sys.stderr)
        sys.exit(1)
    preset = HydraConfig.get().runtime.choices["preset"]
    overrides = [o for o in HydraConfig.get().overrides.task if o.split("=")[0].lstrip("+~") not in ("groups", "preset", "group")]
    render.choose_gl_platform(cfg.gl_platform)
    paths = render_paths(names, preset, overrides)
    for name, (path, done) in paths.items():
        if not done:
            print(f"error: group {name!r} has no render artifact for preset {preset!r}; "
                  f"run `make render GROUP={name} PRESET={preset}` first", file=sys.stderr)
            sys.exit(1)
    try:
        rgb, mask, labels, size = group_views({n: p for n, (p, _) in paths.items()})
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    c = cfg.classifier
    params = OmegaConf.to_container(c, resolve=True)
    keys = {n: p.name for n, (p, _) in paths.items()}
    key = artifact_key(cfg, keys)
    final = Path(cfg.artifacts_dir) / "_groups" / key
    if store.is_complete(final):
        print(f"[groups] skipped (up to date)  {final}")
        return
    tmp = store.temporary_folder(final)
    rng = np.random.default_rng(cfg.seed)
    held = rng.random(len(labels)) < c.val_fraction
    bank = backgrounds.background_bank(c.backgrounds, size, cfg.seed, c.get("background_folder"))
    torch.manual_seed(cfg.seed)
    module = classifier.ClassifierModule(len(names), lr=c.lr, weight_decay=c.weight_decay, weights_path=c.weights,
                                         augment=dict(c.augment), backgrounds=bank, size=size, arch=c.arch,
                                         mobilenet=dict(c.mobilenet))
    t0 = time.perf_counter()
    stats = classifier.train(module, classifier.LabelledViews(rgb[~held], mask[~held], labels[~held]), tmp / "work", tmp,
                             c.max_steps, c.batch_size, cfg.seed, c.checkpoint_every, OmegaConf.to_container(cfg.trainer), cfg.progress)
    val = classifier_stage.validation(module, rgb[held], mask[held], labels[held], names, cfg.seed)["per_class"]
    classifier.save(module, tmp, names, size)
    import shutil

    shutil.rmtree(tmp / "work", ignore_errors=True)
    summary = {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {"val_per_group": val, "views": int(len(labels))}
    store.publish(tmp, final, {"stage": "groups", "key": key, "groups": keys, "params": params, "summary": summary,
                               "wall_s": round(time.perf_counter() - t0, 3), "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    print(f"[groups] ran: {names}, validation accuracy per group {val}  {final}")


if __name__ == "__main__":
    main()
