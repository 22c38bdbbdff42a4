"""The DAG runner on the real tiny preset: real meshes, real renders, real zarr stores."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aoc_core.data import store
from aoc_core.runner.pipeline import StageFailed, execution_order, load_pipeline
from aoc_core.sim import geometry
from tests.conftest import ROOT
from tests.helpers import write_dirty_obj


def statuses(outcomes):
    return {o.stage: o.status for o in outcomes}


def test_pipeline_file_declares_the_dag():
    stages = load_pipeline(ROOT / "pipeline.yaml")
    assert execution_order(stages, "render") == ["objects", "cleanup", "render"]
    with pytest.raises(ValueError, match="unknown stage 'nope'"):
        execution_order(stages, "nope")


def test_render_writes_the_views_store(runner):
    out = runner("render")
    assert statuses(out) == {"objects": "ran", "cleanup": "ran", "render": "ran"}
    folder = out[-1].path
    assert folder.parent == runner.artifacts / "foodboxes" / "render"
    manifest = store.read_manifest(folder)
    assert manifest["key"] == folder.name and manifest["inputs"]["cleanup"]["key"] == out[1].key
    assert manifest["params"]["render"]["n_directions"] == 12 and "torch" in manifest["libraries"]
    assert manifest["wall_s"] > 0
    R, di, ki = geometry.view_grid(12, 2)
    for name in ("strawberry", "blueberry"):
        g = store.open_zarr(folder / name / "views.zarr")
        assert g["rgb"].shape == (24, 32, 32, 3) and g["rgb"].dtype == np.uint8
        assert g["mask"].shape == (24, 32, 32) and g["mask"].dtype == bool
        assert g["diff_fraction"].shape == (24,)
        np.testing.assert_allclose(g["R"][:], R)
        np.testing.assert_array_equal(g["direction_index"][:], di)
        np.testing.assert_array_equal(g["inplane_index"][:], ki)
        assert g["mask"][:].any(axis=(1, 2)).all()  # the object is in every view
        assert (g["diff_fraction"][:] > 0).any() and (g["diff_fraction"][:] == 0).any()
        assert g.attrs["distance_m"] > 0 and len(g.attrs["K_full"]) == 3
    assert (folder / "sheet.png").stat().st_size > 0
    cleanup = store.read_manifest(out[1].path)["summary"]["meshes"]["strawberry"]
    assert cleanup["before"]["vertices"] == 24 and cleanup["after"]["vertices"] == 8


def test_cache_skips_and_reruns_only_what_changed(runner):
    runner("render")
    again = runner("render")
    assert statuses(again) == {"objects": "skipped", "cleanup": "skipped", "render": "skipped"}
    assert all("skipped" in line for line in runner.lines) and len(runner.lines) == 3
    dry = runner("render", "render.n_inplane=3", dry_run=True)
    assert statuses(dry)["render"] == "would run"
    assert "params changed: render.n_inplane: 2 -> 3" in runner.lines[-1]
    changed = runner("render", "render.n_inplane=3")
    assert statuses(changed) == {"objects": "skipped", "cleanup": "skipped", "render": "ran"}
    assert store.open_zarr(changed[-1].path / "blueberry" / "views.zarr")["rgb"].shape[0] == 36
    forced = runner("render", force="cleanup")
    assert statuses(forced) == {"objects": "skipped", "cleanup": "ran", "render": "skipped"}
    assert "forced" in runner.lines[1]


@pytest.mark.slow
def test_seeded_runs_give_identical_arrays_for_any_number_of_workers(tmp_path):
    from tests.conftest import Runner

    a, b = Runner(tmp_path / "a"), Runner(tmp_path / "b")
    oa, ob = a("render", workers=1), b("render", workers=2)
    assert oa[-1].key == ob[-1].key  # worker counts never enter a key
    for name in ("strawberry", "blueberry"):
        ga = store.open_zarr(oa[-1].path / name / "views.zarr")
        gb = store.open_zarr(ob[-1].path / name / "views.zarr")
        for key in ("rgb", "mask", "diff_fraction", "K", "R"):
            np.testing.assert_array_equal(ga[key][:], gb[key][:])


def _files_group(tmp_path, mesh: Path) -> dict:
    good = write_dirty_obj(tmp_path / "good")
    return {
        "name": "mine",
        "source": "files",
        "objects": [{"name": "a", "mesh": str(mesh), "units": "auto"}, {"name": "b", "mesh": str(good), "units": "mm"}],
    }


def _no_leftovers(artifacts: Path):
    leftovers = [p for p in artifacts.rglob("*") if ".tmp-" in p.name]
    complete = [p.parent for p in artifacts.rglob(store.MANIFEST)]
    return leftovers, complete


@pytest.mark.parametrize(
    "problem, message",
    [
        ("missing", "mesh file not found"),
        ("empty", "mesh file is empty"),
        ("nofaces", "mesh has no faces"),
        ("nouv", "mesh has no UV coordinates"),
        ("external", "outside the mesh's folder"),
    ],
)
def test_bad_input_gives_a_clear_error_and_no_artifact(runner, tmp_path, problem, message):
    bad = tmp_path / "bad" / "mesh.obj"
    bad.parent.mkdir()
    if problem == "empty":
        bad.write_text("")
    elif problem == "nofaces":
        bad.write_text("v 0 0 0\nv 1 0 0\n")
    elif problem == "nouv":
        bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    elif problem == "external":
        bad = write_dirty_obj(tmp_path / "ext")
        (tmp_path / "ext" / "mesh.mtl").write_text("newmtl m\nmap_Kd ../../elsewhere.png\n")
        (tmp_path / "elsewhere.png").write_bytes((tmp_path / "ext" / "texture.png").read_bytes())
    with pytest.raises(StageFailed, match=message) as err:
        runner("render", group_cfg=_files_group(tmp_path, bad))
    assert str(bad) in str(err.value)
    leftovers, complete = _no_leftovers(runner.artifacts)
    assert leftovers == [] and complete == []


def test_example_files_group_runs(runner):
    out = runner("render", group="example_files")
    summary = store.read_manifest(out[1].path)["summary"]["meshes"]["juice_lemon"]
    assert summary["units"] == "mm" and summary["extent_m"][2] == pytest.approx(0.2, abs=1e-6)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "aoc.run", *args], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.slow
def test_cli_unknown_group_or_preset_fails_clearly(tmp_path):
    r = _cli("group=nope", f"artifacts_dir={tmp_path}")
    assert r.returncode != 0 and "Could not find 'group/nope'" in r.stderr
    r = _cli("preset=huge", f"artifacts_dir={tmp_path}")
    assert r.returncode != 0 and "Could not find 'preset/huge'" in r.stderr
    r = _cli("preset=tiny", "target=nope", f"artifacts_dir={tmp_path}")
    assert r.returncode == 1 and "unknown stage 'nope'" in r.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_cli_prints_one_status_line_per_stage(tmp_path):
    args = ("target=cleanup", "preset=tiny", "group=bottles", f"artifacts_dir={tmp_path}", "progress=false")
    first, second = _cli(*args), _cli(*args)
    assert first.returncode == 0 and second.returncode == 0
    assert [l.split("]")[1].split()[0] for l in first.stdout.splitlines()] == ["ran", "ran"]
    assert [l.split("]")[1].split()[0] for l in second.stdout.splitlines()] == ["skipped", "skipped"]


def test_a_stage_that_does_not_write_a_declared_output_publishes_nothing(runner, monkeypatch):
    from stages import render as render_stage

    runner("cleanup")
    monkeypatch.setattr(render_stage, "OUTPUTS", [*render_stage.OUTPUTS, "*/never.zarr"])
    with pytest.raises(
        StageFailed, match=r"stage 'render' failed: it did not write its declared outputs \['\*/never.zarr'\]"
    ):
        runner("render")
    folder = runner.artifacts / "foodboxes" / "render"
    assert not folder.exists() or not any(folder.iterdir())  # no artifact, no temporary folder
    monkeypatch.undo()
    out = runner("render")[-1]
    manifest = store.read_manifest(out.path)
    from aoc_core.runner.pipeline import source_revision

    assert manifest["source"] == source_revision()  # the git revision the code came from
    assert (source_revision() is not None) == (ROOT / ".git").exists()
    for name in ("objects.json", "sheet.png"):
        assert (out.path / name).is_file()


def _pid_of(_):
    import os

    return os.getpid()


def _fails_at_one(x):
    if x == 1:
        raise ValueError("unit 1 is bad")
    return x


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_kept_pool_serves_every_call_and_one_that_failed_is_replaced():
    """Inside ``kept`` (a run's stages) the calls share worker processes; a call that fails ends
    them and the next call starts others; ``release`` ends idle ones."""
    from aoc_core.runner import workers

    with workers.kept(2):
        first = set(workers.imap(_pid_of, range(6), 2))
        assert set(workers.imap(_pid_of, range(6), 2)) <= first  # the same processes
        with pytest.raises(ValueError, match="unit 1 is bad"):
            list(workers.imap(_fails_at_one, range(4), 2))
        assert not any(_alive(p) for p in first)
        after = set(workers.imap(_pid_of, range(6), 2))
        assert after and not after & first
        workers.release()  # before a stage that trains: the idle workers end now
        assert not any(_alive(p) for p in after)
