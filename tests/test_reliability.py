"""Faults a hostile user finds, each done for real: a huge crop under a memory limit, a killed
runner with workers, the same picture twice, identical objects, a NaN vertex, damaged bytes,
a wedged checkpoint, two threads, bad arguments to ``step``, a CPU-bound neighbour in another
session."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from aoc_core.active import checks, inference, nbv
from aoc_core.data import bop, store
from tests.conftest import ROOT

slow = pytest.mark.slow


# ------------------------------------------------------------------ memory bounded by the frame
@pytest.mark.slow
def test_a_crop_box_far_larger_than_the_frame_stays_within_a_small_memory_limit():
    """A box a million pixels wide around a 160 x 120 frame (an object 1.5 mm from the camera)
    used to allocate the whole box; under a 1 GB address-space limit it now crops at once."""
    code = (
        "import resource, numpy as np\n"
        "resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))\n"
        "from aoc_core.data import bop\n"
        "rgb = np.full((120, 160, 3), 200, np.uint8)\n"
        "out = bop.crop_square(rgb, np.array([-5e5, -5e5, 5e5, 5e5]), 64)\n"
        "assert out.shape == (64, 64, 3) and out.dtype == np.uint8\n"
        "assert out[0, 0].tolist() == [0, 0, 0] and out[32, 32].tolist() == [200, 200, 200]\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]


def test_a_crop_that_fits_near_the_frame_is_the_box_of_the_frame_resampled():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    inside = bop.crop_square(rgb, np.array([10, 20, 74, 84]), 64)
    assert np.array_equal(inside, rgb[20:84, 10:74])  # the same size: the pixels themselves
    half_out = bop.crop_square(rgb, np.array([-32, 0, 32, 64]), 64)
    assert np.array_equal(half_out[:, 32:], rgb[0:64, 0:32]) and not half_out[:, :32].any()
    huge = bop.crop_square(rgb, np.array([-800.0, -800.0, 960.0, 920.0]), 64)  # far past the frame, the frame in it
    frame_part = huge[29:33, 29:34]  # where the frame lands: (0 + 800) / 1760 * 64 = 29 ...
    assert frame_part.any() and not huge[:20].any() and not huge[-20:].any()


# ------------------------------------------------------------------ the step checks what it is given
@pytest.fixture(scope="module")
def robot(shared):
    out = {o.stage: o for o in shared("classifier")} | {o.stage: o for o in shared("record")}
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    return paths, sc


BAD_STEPS = [
    ("rgb", lambda f: dict(rgb=f.rgb.astype(np.float32) / 255), "uint8"),
    ("rgb", lambda f: dict(rgb=np.zeros((0, 0, 3), np.uint8)), "at least 16"),
    ("rgb", lambda f: dict(rgb=f.rgb[..., 0]), r"\(H, W, 3\)"),
    ("rgb", lambda f: dict(rgb=np.dstack([f.rgb, f.rgb[..., :1]])), "RGBA"),
    ("rgb", lambda f: dict(rgb=f.rgb.transpose(2, 0, 1).copy()), "channels first"),
    ("K", lambda f: dict(K=np.zeros((3, 3))), "fx, fy > 0"),
    ("R_w2c", lambda f: dict(R_w2c=np.full((3, 3), np.nan)), "finite"),
    ("R_w2c", lambda f: dict(R_w2c=f.R_w2c * 1.05), "rotation"),
    ("t_w2c", lambda f: dict(t_w2c=np.array([0.0, np.nan, 0.0])), "finite"),
    ("object_position", lambda f: dict(object_position=-f.R_w2c.T @ f.t_w2c), "in front of the camera"),
    (
        "object_position",
        lambda f: dict(object_position=f.object_position() - 2 * f.R_w2c[2] * np.linalg.norm(f.t_w2c)),
        "behind the camera",
    ),
    (
        "object_position",
        lambda f: dict(object_position=-f.R_w2c.T @ f.t_w2c + f.R_w2c.T @ [0.0, 0.0, 0.0015]),
        "in front of the camera",
    ),
    ("object_position", lambda f: dict(object_position=f.object_position() + 30 * f.R_w2c[0]), "project into"),
    ("object_position", lambda f: dict(object_position=f.object_position() + 1e4 * f.R_w2c[2]), "near enough"),
    ("depth", lambda f: dict(object_position=None, depth=np.zeros((10, 10), np.float32)), "like rgb"),
]


@slow
@pytest.mark.parametrize("argument,change,message", BAD_STEPS, ids=[f"{a}-{m}" for a, _, m in BAD_STEPS])
def test_step_refuses_a_bad_argument_in_one_line_naming_it(robot, argument, change, message):
    paths, sc = robot
    f = sc.frame(sc.im_ids[0])
    clf = inference.ActiveClassifier.from_artifacts(paths)
    args = dict(rgb=f.rgb, K=f.K, R_w2c=f.R_w2c, t_w2c=f.t_w2c, object_position=f.object_position()) | change(f)
    with pytest.raises(ValueError, match=message) as e:
        clf.step(**args, candidates=nbv.Candidates.from_scene(sc))
    assert str(e.value).startswith(f"{argument}: ") and "\n" not in str(e.value)


@slow
@pytest.mark.parametrize(
    "options,message",
    [
        ({"confidence": 2.0}, "confidence: must be"),
        ({"max_moves": -1}, "max_moves: must be"),
        ({"top_k": 0}, "top_k: must be"),
        ({"threshhold": 0.3}, "unknown option 'threshhold'"),
        ({"policy": "greedy"}, "policy: must be one of"),
    ],
)
def test_options_are_checked_when_the_classifier_is_made(robot, options, message):
    with pytest.raises(ValueError, match=message):
        inference.ActiveClassifier.from_artifacts(robot[0], **options)


@slow
def test_the_same_picture_twice_adds_no_evidence(robot):
    """A robot whose move failed sends the same frame and pose again: the answer stays what one
    view gave (marked as a repeat), where it used to grow more confident with every call."""
    paths, sc = robot
    f = sc.frame(sc.im_ids[0])
    cands = nbv.Candidates.from_scene(sc)
    clf = inference.ActiveClassifier.from_artifacts(paths, policy="belief", confidence=0.999, min_gain=-1.0)
    first = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
    again = [clf.step(f.rgb.copy(), f.K, f.R_w2c, f.t_w2c, f.object_position(), cands) for _ in range(3)]
    assert not first.repeated and all(d.repeated for d in again)
    assert all(np.array_equal(d.probs, first.probs) and d.kind == first.kind for d in again)
    assert len(clf.policy.views) == 1
    other = sc.frame(sc.im_ids[1])  # a new pose counts again
    d = clf.step(other.rgb, other.K, other.R_w2c, other.t_w2c, other.object_position(), cands)
    assert not d.repeated and len(clf.policy.views) == 2
    clf.reset()
    assert not clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands).repeated


@slow
def test_two_threads_make_classifiers_at_once(shared):
    from aoc import app

    shared("classifier")
    made, errors = [], []

    def make():
        try:
            made.append(
                app.active_classifier("foodboxes", preset="tiny", overrides=(f"artifacts_dir={shared.artifacts}",))
            )
        except Exception as e:  # noqa: BLE001 - what a thread raised is the finding
            errors.append(e)

    threads = [threading.Thread(target=make) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(made) == 3


# ------------------------------------------------------------------ workers die with their runner
def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_no_process_of_a_killed_runner_outlives_it(tmp_path, sig):
    artifacts = tmp_path / "artifacts"
    env = os.environ | {"PYOPENGL_PLATFORM": "egl"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aoc.run",
            "target=render",
            "preset=tiny",
            f"artifacts_dir={artifacts}",
            "workers=2",
            "render.n_directions=3000",
            "render.chunk=4",
            "progress=false",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    seen: set[int] = set()
    deadline = time.time() + 120
    while time.time() < deadline and len(seen) < 2 and proc.poll() is None:  # the two render workers at work
        seen |= _descendants(proc.pid)
        time.sleep(0.2)
    assert len(seen) >= 2, "the runner never started its workers"
    time.sleep(1.0)
    seen |= _descendants(proc.pid)
    os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=30)
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(p) for p in seen):
        time.sleep(0.1)
    left = [p for p in seen if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"{len(left)} of {len(seen)} processes outlived the runner"
    if sig != signal.SIGKILL:  # it cleaned up after itself and said so in one line
        said = {signal.SIGTERM: "terminated (SIGTERM)", signal.SIGINT: "interrupted"}[sig]
        assert proc.returncode in (130, 143) and said in err and "Traceback" not in err, err[-2000:]
        assert not list(artifacts.glob("*/render/*.tmp-*")), "the temporary folder was left behind"


# ------------------------------------------------------------------ inputs that hide a fault
def _user_group(tmp_path: Path, objects: list[tuple[str, Path]]) -> dict:
    import shutil

    listing = []
    for name, src in objects:
        dst = tmp_path / "meshes" / name
        shutil.copytree(src, dst)
        listing.append({"name": name, "mesh": str(dst / "mesh.obj"), "units": "mm"})
    return {"name": "mine", "source": "files", "allow_external_textures": False, "objects": listing}


@slow
def test_two_objects_no_view_tells_apart_are_an_error_naming_the_pair(runner, tmp_path):
    from aoc_core.runner.pipeline import StageFailed

    lemon = ROOT / "examples" / "mesh_group" / "juice_lemon"
    group = _user_group(tmp_path, [("lemon_a", lemon), ("lemon_b", lemon)])
    with pytest.raises(StageFailed, match="lemon_a.*lemon_b.*look the same from every view"):
        runner("split", group_cfg=group)
    assert not list((runner.artifacts / "mine").glob("split/*"))  # nothing trained on them


@slow
def test_a_vertex_that_is_not_a_number_is_refused_naming_the_file(runner, tmp_path):
    from aoc_core.runner.pipeline import StageFailed

    ex = ROOT / "examples" / "mesh_group"
    group = _user_group(tmp_path, [("lemon", ex / "juice_lemon"), ("strawberry", ex / "juice_strawberry")])
    mesh = Path(group["objects"][0]["mesh"])
    text = mesh.read_text()
    first_v = text.index("\nv ") + 1
    end = text.index("\n", first_v)
    mesh.write_text(text[:first_v] + "v nan nan nan" + text[end:])  # the first vertex, its faces kept
    with pytest.raises(StageFailed, match=f"{mesh}.*not a number"):
        runner("cleanup", group_cfg=group)


@slow
def test_an_object_of_absurd_size_is_refused_at_cleanup_with_its_extent(runner, tmp_path):
    from aoc_core.runner.pipeline import StageFailed

    ex = ROOT / "examples" / "mesh_group"
    group = _user_group(tmp_path, [("lemon", ex / "juice_lemon"), ("strawberry", ex / "juice_strawberry")])
    group["objects"][0]["units"] = "m"  # a carton of millimetres read as metres: tens of metres long
    with pytest.raises(StageFailed, match=r"lemon.*measures .* m.*units"):
        runner("cleanup", group_cfg=group)


# ------------------------------------------------------------------ damage that is noticed
def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))  # the same size: only the hash can tell


@slow
def test_damage_of_the_same_size_is_noticed_wherever_it_is_read(runner):
    """A flipped byte, an edited number: the sizes stay, so only the hashes can tell. Each reader
    refuses: the runner before a stage reads an input, the robot API before it loads weights,
    the results tables before they show a figure."""
    from aoc import app
    from aoc_core.runner.pipeline import StageFailed

    out = {o.stage: o for o in runner("classifier")}
    _flip_a_byte(out["classifier"].path / "classifier.pt")
    with pytest.raises(store.ArtifactError, match="classifier.pt"):
        app.active_classifier("foodboxes", preset="tiny", overrides=(f"artifacts_dir={runner.artifacts}",))
    metrics = out["rank"].path / "metrics.json"
    metrics.write_text(metrics.read_text().replace('"spearman_gt": ', '"spearman_gt": 9', 1))
    with pytest.raises(store.ArtifactError, match="metrics.json"):
        store.read_verified_json(out["rank"].path, "metrics.json")
    render = out["render"].path
    chunk = max((p for p in render.rglob("*") if p.is_file() and "/rgb/c/" in str(p)), key=lambda p: p.stat().st_size)
    _flip_a_byte(chunk)
    with pytest.raises(StageFailed, match=f"render/{render.name} is damaged.*{chunk.relative_to(render)}"):
        runner("split", force="split")
    assert store.is_complete(out["split"].path)  # what was there stays; nothing ran on the damaged views


class _Planted:
    def __reduce__(self):
        return (os.system, (f"touch {PLANTED_MARK}",))


PLANTED_MARK = Path("/tmp/aoc-planted-checkpoint-ran")


def test_a_planted_pickle_as_checkpoint_is_set_aside_unrun(tmp_path, capfd):
    import pickle

    from aoc_core.perception import training

    PLANTED_MARK.unlink(missing_ok=True)
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(pickle.dumps(_Planted()))
    aside = training.set_aside_if_unreadable(ckpt)
    assert aside is not None and aside.is_file() and not ckpt.exists() and not PLANTED_MARK.exists()
    assert "set aside" in capfd.readouterr().err


@slow
def test_an_empty_checkpoint_is_set_aside_and_training_starts_over(runner, capfd):
    """A full disk leaves a 0-byte last.ckpt; the classifier used to fail on it on every run."""
    paths = {o.stage: o for o in runner("classifier", dry_run=True)}
    runner("split")
    work = paths["classifier"].path.with_name(paths["classifier"].path.name + ".work")
    (work / "checkpoints").mkdir(parents=True)
    (work / "checkpoints" / "last.ckpt").write_bytes(b"")
    out = runner("classifier")[-1]
    assert out.status == "ran" and store.is_complete(out.path)
    assert "set aside" in capfd.readouterr().err
    assert not work.exists()


# ------------------------------------------------------------------ what a file or value may hold
def test_metrics_with_nan_are_written_as_json_null(tmp_path):
    store.write_json(tmp_path / "m.json", {"ece": float("nan"), "ok": [1.0, float("inf")]})
    assert json.loads((tmp_path / "m.json").read_text()) == {"ece": None, "ok": [1.0, None]}


def test_number_rule_names_the_argument():
    assert checks.number(3, "top_k", lo=1, integer=True) == 3
    for bad in (0, 1.5, float("nan"), "3", True):
        with pytest.raises(ValueError, match="^top_k: must be an integer >= 1"):
            checks.number(bad, "top_k", lo=1, integer=True)


@pytest.mark.parametrize(
    "override,message",
    [
        ("active.online.trials=0", "active.online.trials: must be an integer >= 1, got 0"),
        ("record.trajectories.active.azimuths=0", "record.trajectories.active.azimuths: must be an integer >= 1"),
        ("seed=1e20", "seed: must be an integer >= 0 and <= 4.29497e+09, got 1e+20"),
        ("active.candidates.elevations_deg=[]", "active.candidates.elevations_deg: must be a non-empty list"),
        ("active.plan_temperature=0", "active.plan_temperature: must be a number >= 1e-12, got 0"),
        ("active.plan=flat", "active.plan: must be one of posterior, top_k, mixture, tempered, got 'flat'"),
    ],
)
def test_values_the_schema_used_to_let_through_are_one_line_naming_the_key(override, message):
    from omegaconf import OmegaConf

    from aoc.app import compose
    from aoc_core.runner import schema

    with pytest.raises(schema.ConfigError, match=re.escape(message)):
        schema.check(OmegaConf.to_container(compose("foodboxes", "tiny", [override]), resolve=True))


def test_more_workers_than_cores_is_refused(tmp_path):
    from aoc.app import PIPELINE, compose
    from aoc_core.runner import schema
    from aoc_core.runner.pipeline import run_pipeline

    cfg = compose("foodboxes", "tiny", [f"artifacts_dir={tmp_path}"])
    with pytest.raises(schema.ConfigError, match="workers: must be at most the .* cores"):
        run_pipeline(cfg, PIPELINE, target="render", workers=4096, dry_run=True, echo=lambda *a: None)


def test_the_groups_index_escapes_a_hostile_folder_name(tmp_path):
    from html.parser import HTMLParser

    from aoc import report
    from aoc.app import compose

    hostile = tmp_path / 'x" onmouseover="alert(1)" y="'
    (hostile / "report").mkdir(parents=True)
    (hostile / "report" / "index.html").write_text("<html></html>")
    report.build(compose("foodboxes", "tiny", [f"artifacts_dir={tmp_path}"]), "tiny")
    links = []

    class Links(HTMLParser):
        def handle_starttag(self, tag, attrs):
            if tag == "a":
                links.append(dict(attrs))

    Links().feed((tmp_path / "index.html").read_text())
    assert links and all(set(a) == {"href"} for a in links), links
    assert any("onmouseover" in a["href"] for a in links)  # the folder is listed, as text in its link


@slow
def test_the_report_shows_the_artifacts_of_the_config_it_is_given(shared):
    """``make report ARGS=seed=1`` used to show the seed-0 page; now seed 1's stages are not run."""
    from aoc import report
    from aoc.app import compose

    shared("rank")
    page = report.build(compose("foodboxes", "tiny", [f"artifacts_dir={shared.artifacts}", "seed=1"]), "tiny")
    assert "not run yet: <code>make rank" in page.read_text()
    page = report.build(compose("foodboxes", "tiny", [f"artifacts_dir={shared.artifacts}"]), "tiny")
    assert "not run yet: <code>make rank" not in page.read_text()


@slow
def test_two_groups_in_one_process_each_record_their_own_mesh_of_a_shared_name(shared):
    """foodboxes and bottles both have a "strawberry": the online trials' mesh cache was keyed by
    the name alone, so a process that ran foodboxes' active stage first (the guard, a tool over
    several groups) rendered bottles' trials with a box. Found by the guard."""
    from aoc_core.active import jobs

    box, bottle = (
        jobs._model(
            {"inputs": {o.stage: str(o.path) for o in shared("cleanup", group=g)}, "record": {"mesh": "source"}},
            "strawberry",
        )
        for g in ("foodboxes", "bottles")
    )
    assert box[0].shape != bottle[0].shape or not np.allclose(box[0], bottle[0])


def _png_header(path: Path, width: int, height: int) -> None:
    """A PNG that says it is ``width x height`` (a header and no pixels): what a reader sees first."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")
    )


@slow
def test_a_huge_texture_is_refused_by_its_size(runner, tmp_path):
    from aoc_core.runner.pipeline import StageFailed

    ex = ROOT / "examples" / "mesh_group"
    group = _user_group(tmp_path, [("lemon", ex / "juice_lemon"), ("strawberry", ex / "juice_strawberry")])
    _png_header(Path(group["objects"][0]["mesh"]).parent / "texture.png", 20000, 20000)
    with pytest.raises(StageFailed, match="texture.png is too large to read .*400000000 pixels"):
        runner("objects", group_cfg=group)
    assert not (runner.artifacts / "mine").exists()  # a failed first run leaves no empty folders


def test_unknown_units_are_refused_before_anything_runs():
    from omegaconf import OmegaConf

    from aoc.app import compose
    from aoc_core.runner import schema

    cfg = OmegaConf.to_container(compose("example_files", "tiny"), resolve=True)
    cfg["group"]["objects"][0]["units"] = "inch"
    with pytest.raises(
        schema.ConfigError, match=r"group.objects\[0\].units: must be one of m, cm, mm, auto, got 'inch'"
    ):
        schema.check(cfg)


# ------------------------------------------------------------------ a neighbour holds a core
def test_threads_for_leaves_the_cores_others_hold():
    from aoc_core.runner.threads import threads_for

    assert [threads_for(2, busy) for busy in (0.0, 0.3, 0.7, 1.0, 3.0)] == [2, 2, 1, 1, 1]
    assert threads_for(8, 2.2) == 6 and threads_for(1, 0.0) == 1


def test_torch_gives_up_the_core_a_neighbour_in_another_session_holds():
    """A CPU-bound process in its own session (nice would not shield this one from it): after one
    look, torch runs one thread fewer; ``restore`` gives the threads back."""
    import torch

    from aoc_core.runner.threads import ThreadGovernor

    before = torch.get_num_threads()
    neighbour = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
    try:
        torch.set_num_threads(2)
        time.sleep(0.3)  # the neighbour is running
        gov = ThreadGovernor(max_threads=2, every_s=0.5)
        assert gov.tick() == 2  # too early to look: unchanged
        time.sleep(1.0)
        assert gov.tick() == 1 and torch.get_num_threads() == 1
        assert gov.steps_at == {2: 1, 1: 1}
        gov.restore()
        assert torch.get_num_threads() == 2
        torch.set_num_threads(1)
        one = ThreadGovernor(every_s=0.0)  # one thread to start with (the tests): never touched
        time.sleep(0.2)
        assert one.tick() == 1 and one.max_threads == 1
    finally:
        neighbour.kill()
        neighbour.wait()
        torch.set_num_threads(before)
