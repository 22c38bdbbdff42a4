"""Shared fixtures: the real Hydra config made tiny, and a runner that records status lines."""

import contextlib
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
if os.environ.get("PYTEST_XDIST_WORKER"):  # several test processes share the cores: one thread each
    import torch

    torch.set_num_threads(1)

import pytest
from hydra.core.global_hydra import GlobalHydra

from aoc.app import ROOT, compose
from aoc_core.runner.pipeline import run_pipeline


def make_cfg(artifacts: Path, *overrides: str, group: str = "foodboxes", preset: str = "tiny"):
    return compose(group, preset, [f"artifacts_dir={artifacts}", *overrides])


class Runner:
    def __init__(self, artifacts: Path, lock: Path | None = None):
        """``lock``: a file that serialises this folder's runs across test processes, so what one
        process builds the others find in the cache instead of building it again."""
        self.artifacts, self.lock = artifacts, lock
        self.lines: list[str] = []

    def __call__(
        self,
        target: str,
        *overrides: str,
        group: str = "foodboxes",
        dry_run=False,
        force=None,
        workers=1,
        group_cfg: dict | None = None,
        shard: tuple[int, int] | None = None,
    ):
        cfg = make_cfg(self.artifacts, *overrides, group=group)
        if group_cfg is not None:  # a group written by the test, as a user's conf/group/<name>.yaml
            cfg.group = group_cfg
        self.lines = []
        from filelock import FileLock

        with FileLock(str(self.lock)) if self.lock else contextlib.nullcontext():
            return run_pipeline(
                cfg,
                ROOT / "pipeline.yaml",
                target=target,
                dry_run=dry_run,
                force=force,
                workers=workers,
                progress=False,
                trainer=dict(cfg.trainer),
                shard=shard,
                echo=self.lines.append,
            )


@pytest.fixture
def runner(tmp_path) -> Runner:
    return Runner(tmp_path / "artifacts")


@pytest.fixture(scope="session")
def shared(tmp_path_factory) -> Runner:
    """One tiny foodboxes pipeline, every stage, built once per test run (with ``pytest -n``, by the
    first worker that needs it; the others find it in the cache). Tests read it and may add
    artifacts of other configs beside it (new keys); a test that damages or forces an artifact uses
    its own ``runner``."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's folder, which every worker's own folder is in
    r = Runner(root / "shared" / "artifacts", lock=root / "shared.lock")
    r("all")
    return r


@pytest.fixture(autouse=True)
def _clear_hydra():
    GlobalHydra.instance().clear()
    yield
    GlobalHydra.instance().clear()


# what builds a pipeline or runs a stage: the fast layer (make test-fast) leaves it out
PIPELINE_FIXTURES = {"shared", "runner", "tiny_active", "robot"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if PIPELINE_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
