"""The group classifier: ``python -m aoc.groups 'groups=[foodboxes,bottles]' preset=cpu``.

Trains (cached) :mod:`aoc_core.perception.groups` on the rendered views of every group named (their
``render`` artifacts must exist: ``make render GROUP=<name>``; with them their ``cleanup``) into
``<artifacts>/_groups/<key>/``, and gives the robot-facing
:func:`grouped_active_classifier` over them.
"""

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from aoc.app import active_classifier, artifact_paths, cli, compose
from aoc_core.perception import groups as group_job
from aoc_core.runner.pipeline import run_keyed
from aoc_core.sim import render


def render_paths(names: list[str], preset: str, overrides: list[str]) -> dict[str, dict[str, tuple[Path, bool]]]:
    """The ``render`` and ``cleanup`` artifacts of every group under the same preset and
    overrides, each with whether it is complete."""
    return {n: artifact_paths(n, preset, "render", overrides) for n in names}


def _inputs(paths: dict[str, dict[str, tuple[Path, bool]]]) -> dict[str, Path]:
    return group_job.inputs_of(
        {n: p["render"][0] for n, p in paths.items()}, {n: p["cleanup"][0] for n, p in paths.items()}
    )


def _run(cfg: DictConfig, paths: dict[str, dict], dry_run: bool = False, echo=print):
    return run_keyed(
        group_job,
        group_job.params_of(cfg),
        _inputs(paths),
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
    outcome = _run(cfg, render_paths(names, preset, overrides), dry_run=True, echo=lambda *a: None)
    return outcome.path, outcome.status == "skipped"


def grouped_active_classifier(groups: list[str], preset: str = "cpu", overrides: tuple[str, ...] = (), **options):
    """The :class:`~aoc_core.active.grouped.GroupedActiveClassifier` of ``make groups GROUPS=<a,b>`` and
    of ``make classifier`` of every group (found by their cache keys; nothing is run)."""
    from aoc_core.active.grouped import GroupedActiveClassifier

    path, done = locate(groups, preset, list(overrides))
    if not done:
        raise FileNotFoundError(
            f"no complete group classifier for {groups} preset={preset} {list(overrides)}; "
            f"run `make groups GROUPS={','.join(groups)} PRESET={preset}` first"
        )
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
    overrides = [
        o for o in HydraConfig.get().overrides.task if o.split("=")[0].lstrip("+~") not in ("groups", "preset", "group")
    ]
    render.choose_gl_platform(cfg.gl_platform)
    paths = render_paths(names, preset, overrides)
    for name, found in paths.items():
        if not found["render"][1]:
            print(
                f"error: group {name!r} has no render artifact for preset {preset!r}; "
                f"run `make render GROUP={name} PRESET={preset}` first",
                file=sys.stderr,
            )
            sys.exit(1)
    _run(cfg, paths)


if __name__ == "__main__":
    main()
