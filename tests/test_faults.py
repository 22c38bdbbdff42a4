"""Faults done for real: kill -9 of a training process, planted and damaged files, full disks,
read-only folders, bad configs and bad user files. Each ends in a clear message and a state the
next run recovers from."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from aoc.app import split_overrides
from aoc_core.data import store
from aoc_core.runner import schema, shards
from aoc_core.runner.pipeline import StageFailed
from aoc_core.sim import meshes
from tests.conftest import ROOT, Runner
from tests.helpers import colour_box, copy_of_shared


def _cli(*args, env=None):
    return subprocess.run(
        [sys.executable, "-m", "aoc.run", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
    )


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp-" in p.name]


# 1. kill -9 during training, then a rerun resumes from the last checkpoint --------------------------------------


@pytest.mark.slow
def test_training_killed_with_sigkill_resumes_from_its_checkpoint(shared, tmp_path):
    """The classifier's training, killed in a process of its own. The AAE's goes through the same
    fit (aoc_core.perception.training.fit); tests/test_aae.py resumes it in-process."""
    stage, total, every = "classifier", 16, 4
    art = tmp_path / "a"
    copy_of_shared(shared, art, ["objects", "cleanup", "render", "encoder", "codebook", "rank", "split"])
    args = [
        f"target={stage}",
        "preset=tiny",
        f"artifacts_dir={art}",
        "progress=false",
        f"classifier.max_steps={total}",
        f"classifier.checkpoint_every={every}",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "aoc.run", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    folder = art / "foodboxes" / stage
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if list(folder.glob("*.work/checkpoints/last.ckpt")):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "training finished before it could be killed: raise max_steps"
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _leftovers(folder), "a killed run leaves its temporary folder (it cannot clean up after kill -9)"
    again = _cli(*args)
    assert again.returncode == 0, again.stderr[-3000:]
    done = [p for p in folder.iterdir() if store.is_complete(p)]
    assert len(done) == 1
    manifest = store.read_manifest(done[0])
    assert manifest["summary"]["resumed_from_step"] >= every
    assert manifest["summary"]["steps"] == total
    assert not _leftovers(folder), "the rerun removes the dead run's temporary folder"
    assert not list(folder.glob("*.work")), "checkpoints are removed once the stage is complete"


# 2. a failing stage, a full disk: nothing half-written stays --------------------------------------------------


@pytest.mark.slow
def test_full_disk_ends_in_one_line_and_leaves_no_temporary_folder(tmp_path):
    """A real full disk: ARTIFACTS on a tmpfs too small for the render stage, then made larger."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (not root, or mount refused)")
    try:
        r = _cli("target=render", "preset=tiny", f"artifacts_dir={disk}", "progress=false")
        assert r.returncode == 1, r.stdout + r.stderr
        last = r.stderr.strip().splitlines()
        assert len(last) == 1 and "no space left on the device" in last[0] and "Traceback" not in r.stderr
        assert not _leftovers(disk), "the failed stage's temporary folder is removed"
        subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)
        again = _cli("target=render", "preset=tiny", f"artifacts_dir={disk}", "progress=false")
        assert again.returncode == 0, again.stderr[-2000:]
        assert "[render ] ran" in again.stdout and not _leftovers(disk)
    finally:
        subprocess.run(["umount", str(disk)])


@pytest.mark.slow
def test_a_dead_processes_temporary_folder_is_removed_by_the_next_run(tmp_path):
    r = Runner(tmp_path / "a")
    objects = r("objects")[0].path
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    import socket

    stale = objects.parent / f"{objects.name}.tmp-{socket.gethostname()}-{dead.pid}"
    stale.mkdir()
    (stale / "views.bin").write_bytes(b"x" * 1000)
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    alive = objects.parent / f"{objects.name}.tmp-{socket.gethostname()}-{sleeper.pid}"  # a running job's
    alive.mkdir()
    try:
        r("objects", force="objects")
        assert not stale.exists()
        assert alive.exists()
    finally:
        sleeper.kill()


# 3. a truncated copy is not complete -------------------------------------------------------------------------


@pytest.mark.slow
def test_truncated_artifact_is_not_taken_as_complete(tmp_path):
    r = Runner(tmp_path / "a")
    first = r("render")
    folder = first[-1].path
    zarr_files = [p for p in folder.rglob("*") if p.is_file() and p.name != store.MANIFEST and p.stat().st_size > 0]
    zarr_files[0].write_bytes(b"")  # a truncated copy
    assert not store.is_complete(folder)
    dry = r("render", dry_run=True)
    assert dry[-1].status == "would run"
    again = r("render")
    assert again[-1].status == "ran" and store.is_complete(folder) and not store.verify(folder)
    (folder / store.MANIFEST).write_text("")  # a 0-byte manifest
    assert r("render", dry_run=True)[-1].status == "would run"


def test_manifest_lists_every_output_with_its_hash(tmp_path):
    out = Runner(tmp_path / "a")("objects")[0].path
    files = store.read_manifest(out)["files"]
    on_disk = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and p.name != store.MANIFEST}
    assert set(files) == on_disk and "objects.json" in files
    assert files["objects.json"]["sha256"] == store.file_digest(out / "objects.json")
    (out / "objects.json").write_text((out / "objects.json").read_text().replace("strawberry", "strawberrx"))
    assert store.verify(out) == ["objects.json"]


# 4. FORCE replaces the artifact ------------------------------------------------------------------------------


@pytest.mark.slow
def test_force_replaces_the_published_artifact(tmp_path):
    r = Runner(tmp_path / "a")
    folder = r("objects")[0].path
    (folder / "marker").write_text("old run")
    before = store.read_manifest(folder)["created"]
    time.sleep(1.1)
    out = r("objects", force="objects")[0]
    assert out.status == "ran" and out.reason == "forced" and out.path == folder
    assert not (folder / "marker").exists()
    assert store.read_manifest(folder)["created"] != before
    assert not _leftovers(tmp_path / "a")


# 5. validate follows the content of the user's recordings ---------------------------------------------------


def test_validate_reruns_when_the_recorded_images_change(tmp_path, shared):
    import shutil

    r = shared
    record = r("record")[-1].path
    mine = tmp_path / "mine"
    shutil.copytree(record / "bop" / "test_classification", mine)
    args = (f"validate.bop_split={mine}",)
    first = {o.stage: o for o in r("validate", *args)}["validate"]
    assert first.status == "ran"
    assert {o.stage: o for o in r("validate", *args, dry_run=True)}["validate"].status == "skipped"
    image = sorted(mine.glob("*/rgb/*.png"))[0]
    Image.fromarray(255 - np.asarray(Image.open(image))).save(image)  # replaced in place, same name
    again = {o.stage: o for o in r("validate", *args, dry_run=True)}["validate"]
    assert again.status == "would run" and again.key != first.key
    moved = tmp_path / "moved"
    shutil.copytree(mine, moved)  # the same recordings elsewhere: the same key
    assert {o.stage: o for o in r("validate", f"validate.bop_split={moved}", dry_run=True)}["validate"].key == again.key


# 6. PLY textures: checked and keyed ------------------------------------------------------------------------


def write_ply(folder: Path, texture: str | None = "tex.png") -> Path:
    box = colour_box(tex_px=32)
    folder.mkdir(parents=True, exist_ok=True)
    head = ["ply", "format ascii 1.0"] + ([f"comment TextureFile {texture}"] if texture else [])
    head += [
        f"element vertex {len(box.vertices)}",
        "property float x",
        "property float y",
        "property float z",
        "property float s",
        "property float t",
        f"element face {len(box.faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    rows = [f"{x} {y} {z} {u} {v}" for (x, y, z), (u, v) in zip(box.vertices, box.uv)]
    rows += [f"3 {a} {b} {c}" for a, b, c in box.faces]
    (folder / "mesh.ply").write_text("\n".join(head + rows) + "\n")
    if texture and "/" not in texture:
        Image.fromarray(box.texture).save(folder / texture)
    return folder / "mesh.ply"


def test_ply_texture_missing_outside_or_absent_is_refused(tmp_path):
    good = write_ply(tmp_path / "good")
    mesh = meshes.check_mesh_file(good)
    assert mesh.visual.material.image.size == (32, 32)
    (tmp_path / "good" / "tex.png").unlink()
    with pytest.raises(meshes.MeshError, match="which does not exist"):
        meshes.check_mesh_file(good)
    with pytest.raises(meshes.MeshError, match="outside the mesh's folder"):
        meshes.check_mesh_file(write_ply(tmp_path / "out", "../good/tex.png"))
    with pytest.raises(meshes.MeshError, match="names no texture file"):
        meshes.check_mesh_file(write_ply(tmp_path / "none", None))


def test_changing_a_ply_texture_reruns_objects(tmp_path):
    a, b = write_ply(tmp_path / "a"), write_ply(tmp_path / "b")
    group = {
        "name": "plys",
        "source": "files",
        "objects": [{"name": "a", "mesh": str(a), "units": "m"}, {"name": "b", "mesh": str(b), "units": "m"}],
    }
    r = Runner(tmp_path / "art")
    first = r("objects", group_cfg=group)[0]
    assert first.status == "ran"
    tex = tmp_path / "a" / "tex.png"
    Image.fromarray(255 - np.asarray(Image.open(tex))).save(tex)
    second = r("objects", group_cfg=group)[0]
    assert second.status == "ran" and second.key != first.key


# 7. obj_ids and difference masks are not dropped or resized silently ----------------------------------------


def test_frames_of_unmapped_obj_ids_are_an_error_not_dropped(tmp_path, shared):
    r = shared
    record = r("record")[-1].path
    split = record / "bop" / "test_classification"
    with pytest.raises(StageFailed, match=r"frames annotate obj_id \[2\], which validate.obj_ids .* does not map"):
        r("validate", f"validate.bop_split={split}", "+validate.obj_ids={1: strawberry}")
    out = {
        o.stage: o
        for o in r(
            "validate",
            f"validate.bop_split={split}",
            "+validate.obj_ids={1: strawberry}",
            "validate.ignore_obj_ids=[2]",
        )
    }["validate"]
    metrics = json.loads((out.path / "metrics.json").read_text())
    assert metrics["per_class_accuracy"]["blueberry"] is None and metrics["n"]["all"] > 0


@pytest.mark.parametrize(
    "content,message", [("wrong size", "is 16x16 px, its texture 512x512"), ("not an image", "is not a readable image")]
)
def test_bad_difference_mask_is_refused_with_the_object_named(tmp_path, content, message):
    src = ROOT / "examples" / "mesh_group"
    bad = tmp_path / "bad_mask.png"
    if content == "wrong size":
        Image.new("L", (16, 16)).save(bad)
    else:
        bad.write_text("this is text")
    group = {
        "name": "juices",
        "source": "files",
        "objects": [
            {
                "name": "juice_lemon",
                "mesh": str(src / "juice_lemon" / "mesh.obj"),
                "units": "mm",
                "diff_mask": str(bad),
            },
            {"name": "juice_strawberry", "mesh": str(src / "juice_strawberry" / "mesh.obj"), "units": "mm"},
        ],
    }
    with pytest.raises(StageFailed, match=f"difference mask of object 'juice_lemon' {message}"):
        Runner(tmp_path / "a")("objects", group_cfg=group)
    assert not _leftovers(tmp_path / "a")


# 8. names never become paths outside ARTIFACTS ------------------------------------------------------------


@pytest.mark.parametrize("name", ["../../../x", "a/b", "..", ".hidden", "", "a b"])
@pytest.mark.slow
def test_object_names_must_be_safe_identifiers(tmp_path, name):
    group = {"name": "g", "source": "procedural", "generator": "foodbox", "variants": [name, "blueberry"]}
    with pytest.raises(schema.ConfigError, match=r"group.variants\[0\]: object name must be a name of letters"):
        Runner(tmp_path / "a")("objects", group_cfg=group)
    assert not (tmp_path / "a").exists() and not (tmp_path / "x").exists()
    files = {
        "name": "g",
        "source": "files",
        "objects": [{"name": name, "mesh": "m.obj"}, {"name": "b", "mesh": "m.obj"}],
    }
    with pytest.raises(schema.ConfigError, match=r"group.objects\[0\]"):
        Runner(tmp_path / "a")("objects", group_cfg=files)
    with pytest.raises(schema.ConfigError, match="group.name"):
        Runner(tmp_path / "a")("objects", group_cfg={**group, "name": "../up", "variants": ["a", "b"]})


# 9. a planted shard part is refused, never executed -------------------------------------------------------


@pytest.mark.slow
def test_planted_pickle_in_a_shared_parts_folder_never_runs(tmp_path):
    r = Runner(tmp_path / "a")
    r("cleanup")
    parts = [r("render", shard=(i, 2))[-1].path for i in range(2)]
    marker = tmp_path / "pwned"
    payload = (
        f"import os\nclass P:\n    def __reduce__(self):\n        return (os.system, ('touch {marker}',))\n"
        "import numpy as np\n"
        "np.savez(os.path.join('{folder}', 'arrays.npz'), **{'0/rgb': np.array([P()], dtype=object)})\n"
    )
    folder = parts[0]
    (folder / "arrays.npz").unlink()
    subprocess.run([sys.executable, "-c", payload.replace("{folder}", str(folder))], check=True)
    with pytest.raises(StageFailed, match="arrays.npz does not match the part's manifest"):
        r("render")
    assert not marker.exists()
    # the attacker also rewrites the manifest's hash: the npz is still read without pickle
    m = store.read_manifest(folder)
    m["files"]["arrays.npz"] = store.file_digest(folder / "arrays.npz")
    store.write_json(folder / store.MANIFEST, m)
    with pytest.raises(StageFailed, match="holds objects, not plain arrays|does not match"):
        r("render")
    assert not marker.exists()
    assert not list(Path(folder).glob("*.pkl"))
    assert shards.PART_FILES == ("arrays.npz", "fields.json")


# 10. ARGS through make: dicts with blanks and braces arrive as one override ------------------------------


def test_split_overrides_keeps_dicts_lists_and_quotes_whole():
    assert split_overrides("a=1  +v.obj_ids={1: a, 2: b} l=[1, 2] q='p q'") == [
        "a=1",
        "+v.obj_ids={1: a, 2: b}",
        "l=[1, 2]",
        "q='p q'",
    ]
    with pytest.raises(ValueError, match="unclosed bracket"):
        split_overrides("a={1: b")


@pytest.mark.slow
def test_make_takes_an_artifacts_folder_with_a_blank_in_its_name(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MAKE", "AOC_"))}
    folder = tmp_path / "my artifacts"
    r = subprocess.run(
        ["make", "--no-print-directory", "cleanup", "PRESET=tiny", f"ARTIFACTS={folder}", "WORKERS=1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert store.is_complete(next((folder / "foodboxes" / "cleanup").iterdir()))
    assert not (tmp_path / "my").exists()  # one folder, not two words


@pytest.mark.slow
def test_make_passes_a_dict_in_args_unsplit(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    r = subprocess.run(
        [
            "make",
            "--no-print-directory",
            "dry-run",
            "PRESET=tiny",
            f"ARTIFACTS={tmp_path}",
            "ARGS=+validate.obj_ids={1: strawberry, 2: blueberry} validate.crop=mask",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "[validate" in r.stdout and "would run" in r.stdout
    bad = subprocess.run(
        ["make", "--no-print-directory", "dry-run", "PRESET=tiny", f"ARTIFACTS={tmp_path}", "ARGS=validate.crop=nope"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
    )
    assert bad.returncode != 0 and "validate.crop: must be one of pose, mask, got 'nope'" in bad.stderr


# 11. one line naming the key, never a traceback ----------------------------------------------------------


@pytest.mark.parametrize(
    "override,message",
    [
        ("render.size=abc", "render.size: must be an integer >= 16 and <= 1024, got 'abc'"),
        ("render.size=0", "render.size: must be an integer >= 16 and <= 1024, got 0"),
        ("render.size=-1", "render.size: must be an integer >= 16 and <= 1024, got -1"),
        ("aae.max_steps=2.5", "aae.max_steps: must be an integer >= 1, got 2.5"),
        ("split.threshold=1.5", "split.threshold: must be a number >= 0 and <= 1, got 1.5"),
        ("active.aggregate=median", "active.aggregate: must be one of mean, max, got 'median'"),
        ("encoder.kind=sift", "encoder.kind: must be one of aae, mobilenet, got 'sift'"),
        ("active.robot.kind=ur5", "active.robot.kind: must be one of panda, workspace, urdf, got 'ur5'"),
        ("active.robot.kind=urdf", "active.robot.urdf: kind=urdf needs it (a file)"),
    ],
)
@pytest.mark.slow
def test_bad_config_values_are_one_line_naming_the_key(tmp_path, override, message):
    r = _cli("target=render", "preset=tiny", f"artifacts_dir={tmp_path}", override)
    assert r.returncode == 1
    assert r.stderr.strip() == f"error: {message}"
    assert not list(tmp_path.rglob("*.tmp-*")) and not (tmp_path / "foodboxes").exists()


@pytest.mark.slow
def test_every_shipped_group_and_preset_passes_the_schema():
    from omegaconf import OmegaConf

    from aoc.app import compose

    shipped = sorted(
        p.relative_to(ROOT / "conf" / "group").with_suffix("") for p in (ROOT / "conf" / "group").rglob("*.yaml")
    )
    assert "catalogue/honey_boxes" in map(str, shipped)  # the generated pairs of `make bench-scale` too
    for group in map(str, shipped):
        for preset in ("tiny", "cpu", "paper"):
            schema.check(OmegaConf.to_container(compose(group, preset), resolve=True))


def test_scene_camera_that_is_a_list_is_named(tmp_path, shared):
    r = shared
    record = r("record")[-1].path
    import shutil

    mine = tmp_path / "mine"
    shutil.copytree(record / "bop" / "test_classification", mine)
    cam = sorted(mine.glob("*/scene_camera.json"))[0]
    cam.write_text("[]")
    with pytest.raises(StageFailed, match=r"scene_camera.json: expected an object keyed by image id, got a JSON list"):
        r("validate", f"validate.bop_split={mine}")


def test_read_only_artifacts_folder_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    # root ignores permission bits: a read-only bind mount, else an immutable folder, else chmod
    how = ["mount", "--bind", "-o", "ro", str(ro), str(ro)], ["umount", str(ro)]
    if subprocess.run(how[0], capture_output=True).returncode != 0:
        how = ["chattr", "+i", str(ro)], ["chattr", "-i", str(ro)]
        if subprocess.run(how[0], capture_output=True).returncode != 0:
            how = None
            ro.chmod(0o555)
    try:
        probe = subprocess.run(["touch", str(ro / "probe")], capture_output=True)
        assert probe.returncode != 0, "the folder could not be made read-only"
        r = _cli("target=objects", "preset=tiny", f"artifacts_dir={ro}")
        assert r.returncode == 1
        assert r.stderr.startswith(f"error: artifacts_dir: cannot write to {ro}") and "Traceback" not in r.stderr
    finally:
        if how:
            subprocess.run(how[1])
        ro.chmod(0o755)


# 12. split.threshold=0 keeps the least ambiguous views, never none -----------------------------------------


def test_split_threshold_zero_keeps_the_least_ambiguous_views(tmp_path, shared):
    r = shared
    out = {o.stage: o for o in r("split", "split.threshold=0.0")}
    counts = store.read_manifest(out["split"].path)["summary"]["views"]
    rank = out["rank"].path
    for name, c in counts.items():
        amb = store.open_zarr(rank / name / "rank.zarr")["ambiguity"][:]
        assert amb.min() == 0.0
        assert 0 < c["kept"] < c["of"]
