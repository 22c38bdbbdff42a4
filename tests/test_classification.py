"""Recordings, threshold split, classifier and validation on the real tiny pipeline (real renders,
real Lightning training, real BOP files), and the threshold sweep through Hydra multirun."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from PIL import Image

from aoc_core.data import bop, store
from aoc_core.runner.pipeline import Context
from stages import split as split_stage
from tests.conftest import ROOT, make_cfg
from tests.helpers import copy_of_shared


@pytest.fixture(scope="module")
def tiny(shared):
    return shared, {o.stage: o for o in shared("validate")}


def test_record_writes_a_bop_dataset_that_reads_back(tiny):
    runner, out = tiny
    root = out["record"].path / "bop"
    assert json.loads((root / "objects.json").read_text()) == [
        {"obj_id": 1, "name": "strawberry"},
        {"obj_id": 2, "name": "blueberry"},
    ]
    assert (root / "models" / "obj_000002.ply").is_file()
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert info["1"]["size_z"] == pytest.approx(260.0, rel=1e-3)  # the foodbox is 0.26 m tall, in mm
    cls = bop.scenes(root / "test_classification")
    assert len(cls) == 4 and len(bop.scenes(root / "test_active")) == 4  # 2 objects x 2 placements
    scenes = json.loads((root / "scenes.json").read_text())
    for sc in cls:
        assert len(sc.im_ids) == 4  # tiny: 1 circle x 4 azimuths
        obj = scenes["classification"][str(int(sc.folder.name))]
        for frame in sc.frames(depth=True):
            assert frame.rgb.shape == (120, 160, 3)
            [ann] = frame.gt
            assert ann.obj_id == obj["obj_id"]
            mask = np.asarray(Image.open(sc.mask_path(frame.im_id, 0, "mask"))) > 0
            visib = np.asarray(Image.open(sc.mask_path(frame.im_id, 0))) > 0
            assert visib.sum() > 200 and not (visib & ~mask).any()
            # the ground-truth pose is right: the object centre projects into its mask, and the
            # depth there is nearer than the centre by at most half the box's diagonal (0.165 m)
            u, v = (frame.K @ ann.t_m2c)[:2] / ann.t_m2c[2]
            assert mask[int(round(v)), int(round(u))]
            d = frame.depth[int(round(v)), int(round(u))]
            assert d == 0 or ann.t_m2c[2] - 0.165 < d < ann.t_m2c[2]
            # the camera is on the trajectory's circle: 0.5 m from the object centre
            assert np.linalg.norm(ann.t_m2c) == pytest.approx(0.5, abs=1e-6)
    assert (out["record"].path / "frames.png").stat().st_size > 0


def test_split_keeps_views_at_or_below_the_threshold(tiny):
    runner, out = tiny
    summary = store.read_manifest(out["split"].path)["summary"]
    for name in ("strawberry", "blueberry"):
        g = store.open_zarr(out["split"].path / name / "split.zarr")
        amb, index = g["ambiguity"][:], g["index"][:]
        assert len(amb) == 24 and np.array_equal(index, np.nonzero(amb <= 0.5 + 1e-9)[0])
        assert summary["views"][name]["kept"] == len(index) > 0
        rank = store.open_zarr(out["rank"].path / name / "rank.zarr")
        assert (
            np.abs(amb[:, None] - rank["ambiguity"][:][None]).min(1) < 1e-6
        ).all()  # each view takes a label view's value


def test_split_that_leaves_an_object_without_views_is_an_error(tiny, tmp_path):
    runner, out = tiny
    rank = tmp_path / "rank"
    for name in ("strawberry", "blueberry"):  # a ranking where every view of blueberry is ambiguous
        src = store.open_zarr(out["rank"].path / name / "rank.zarr")
        g = store.open_zarr(rank / name / "rank.zarr", mode="w")
        g.create_array("direction", data=src["direction"][:])
        g.create_array(
            "ambiguity", data=np.full(src["ambiguity"].shape[0], 0.9 if name == "blueberry" else 0.1, np.float32)
        )
    ctx = Context(
        "split",
        "foodboxes",
        OmegaConf.create({"split": {"threshold": 0.5}}),
        {"render": out["render"].path, "rank": rank},
        tmp_path / "out",
    )
    with pytest.raises(ValueError, match=r"leaves no training views for: blueberry \(least ambiguous view: 0.900\)"):
        split_stage.run(ctx)


def test_classifier_writes_weights_that_load_and_is_seeded(tiny):
    runner, out = tiny
    folder = out["classifier"].path
    model = json.loads((folder / "model.json").read_text())
    assert model["classes"] == ["strawberry", "blueberry"] and model["size"] == 32
    state = torch.load(folder / "classifier.pt", weights_only=True)
    assert model["arch"] == "mobilenet" and state["fc.1.weight"].shape == (
        2,
        1280,
    )  # the default: the encoder's trunk, a new head
    summary = store.read_manifest(folder)["summary"]
    assert (
        summary["steps"] == 3
        and summary["images_per_s"] > 0
        and sum(summary["steps_at_threads"].values()) == 3
        and set(summary["val"]["per_class"]) == set(model["classes"])
    )
    assert (folder / "inputs.png").is_file() and list((folder / "logs").rglob("metrics.csv"))
    again = runner("classifier", force="classifier")[-1]
    assert again.status == "ran" and again.key == out["classifier"].key
    state2 = torch.load(again.path / "classifier.pt", weights_only=True)
    assert all(torch.equal(state[k], state2[k]) for k in state)
    r18 = runner("classifier", "classifier.arch=resnet18")[-1].path  # the paper's classifier, an option
    assert json.loads((r18 / "model.json").read_text())["arch"] == "resnet18"
    assert torch.load(r18 / "classifier.pt", weights_only=True)["fc.weight"].shape == (2, 512)


def test_validate_reports_buckets_and_confusion(tiny):
    runner, out = tiny
    m = json.loads((out["validate"].path / "metrics.json").read_text())
    assert [b["bucket"] for b in m["buckets"]] == ["lt_0.25", "lt_0.5", "lt_0.75", "all"]
    n = [b["n"] for b in m["buckets"]]
    assert n[-1] == 16 and n == sorted(n)  # 2 objects x 2 placements x 4 frames; buckets nest
    for b in m["buckets"]:
        cm = np.array(b["confusion"])
        assert cm.sum() == b["n"]
        if b["n"]:
            assert b["accuracy"] == pytest.approx(np.trace(cm) / cm.sum())
    lines = (out["validate"].path / "predictions.csv").read_text().splitlines()
    assert len(lines) == 17 and lines[0].startswith("scene,im_id,object,predicted")
    predicted = [line.split(",")[3] for line in lines[1:]]
    shares = {n: predicted.count(n) / len(predicted) for n in m["classes"]}
    assert m["one_class_fraction"] == pytest.approx(max(shares.values()))
    assert m["prediction_share"] == pytest.approx(shares)
    for name in ("confusion.png", "crops.png"):
        assert (out["validate"].path / name).stat().st_size > 0
    det = m["detector"]  # the RGB-D tabletop detector on every frame (one object, a distractor box)
    assert det["n"] == 16 and det["missed"] == 0 and det["median_iou"] > 0.7 and det["median_position_error_m"] < 0.05


def test_validate_crops_the_same_in_one_process_or_two(tiny):
    """The validate stage computes its scenes in its worker processes: the crops, their truth,
    ambiguity and rows, and the tabletop detector's figures are those of one process, in order."""
    from aoc_core.data import artifacts
    from aoc_core.perception import validation
    from aoc_core.runner import shards

    runner, out = tiny
    c = OmegaConf.create({"crop": "pose", "detector": True, "ignore_obj_ids": []})
    names = ["strawberry", "blueberry"]
    labels = {n: (g["direction"][:], g["ambiguity"][:]) for n in names for g in [artifacts.rank(out["rank"].path, n)]}
    hulls = {k + 1: artifacts.hull(out["cleanup"].path, n) for k, n in enumerate(names)}
    scenes = bop.scenes(out["record"].path / "bop" / "test_classification")
    args = (scenes, {1: names[0], 2: names[1]}, names, labels, hulls, c, 64, 1.2)
    one = validation.recorded_crops(*args)
    two = validation.recorded_crops(*args, mapper=lambda fn, units: shards.map_units(fn, units, 2))
    assert len(one.crops) == 16 and len(one.found) == 16
    np.testing.assert_array_equal(np.stack(one.crops), np.stack(two.crops))
    assert (one.truth, one.ambiguity, one.rows, one.found) == (two.truth, two.ambiguity, two.rows, two.found)


def test_validate_reads_the_users_own_recordings(tiny, tmp_path):
    """Recordings from elsewhere: a BOP split folder and an obj_id -> object map."""
    import shutil

    runner, out = tiny
    mine = tmp_path / "my_recordings"
    shutil.copytree(out["record"].path / "bop" / "test_classification" / "000003", mine / "000042")  # blueberry
    gt = json.loads((mine / "000042" / "scene_gt.json").read_text())
    for anns in gt.values():
        anns[0]["obj_id"] = 7
    (mine / "000042" / "scene_gt.json").write_text(json.dumps(gt))
    res = runner("validate", f"validate.bop_split={mine}", "+validate.obj_ids={7: blueberry}")[-1]
    m = json.loads((res.path / "metrics.json").read_text())
    assert res.status == "ran" and m["n"]["all"] == 4 and m["split"] == str(mine)
    assert m["per_class_accuracy"]["strawberry"] is None
    with pytest.raises(Exception, match="does not have"):
        runner("validate", f"validate.bop_split={mine}", "+validate.obj_ids={7: cornflakes}")


@pytest.mark.slow
def test_sweep_runs_every_threshold_shares_upstream_and_summarises(shared, tmp_path):
    art = tmp_path / "artifacts"
    upstream = ["objects", "cleanup", "render", "encoder", "codebook", "rank", "record"]
    copy_of_shared(shared, art, [*upstream, "split", "classifier", "validate"])  # the default threshold's, 0.5
    common = ["preset=tiny", f"artifacts_dir={art}", "progress=false"]
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], cwd=ROOT, capture_output=True, text=True)
    sweep = run("aoc.run", "-m", "target=validate", "split.threshold=0.5,1.0", *common)
    assert sweep.returncode == 0, sweep.stderr[-2000:]
    for stage in ("render", "rank", "record"):  # one artifact, read by both jobs
        assert len([p for p in (art / "foodboxes" / stage).iterdir() if not p.name.endswith(".work")]) == 1
    for stage in ("split", "classifier", "validate"):  # one each per threshold
        assert len(list((art / "foodboxes" / stage).glob("*/manifest.json"))) == 2
    read = [store.read_manifest(m.parent)["inputs"] for m in (art / "foodboxes" / "validate").glob("*/manifest.json")]
    assert all(read[0][s]["key"] == read[1][s]["key"] for s in ("render", "rank", "record"))
    assert read[0]["classifier"]["key"] != read[1]["classifier"]["key"]
    res = run("aoc.summary", "sweep.thresholds=[0.5,1.0]", *common)
    assert res.returncode == 0, res.stderr[-2000:]
    [folder] = list((art / "foodboxes" / "summary").glob("*/summary.json"))
    summary = json.loads(folder.read_text())
    assert summary["best_threshold"] in (0.5, 1.0)
    assert {(r["threshold"], r["bucket"]) for r in summary["rows"]} == {
        (t, b) for t in (0.5, 1.0) for b in ("lt_0.25", "lt_0.5", "lt_0.75", "all")
    }
    assert all(set(r) == {"threshold", "bucket", "accuracy", "n"} for r in summary["rows"])
    assert (folder.parent / "accuracy.png").stat().st_size > 0 and "| 0.5 |" in (folder.parent / "table.md").read_text()
    missing = run("aoc.summary", "sweep.thresholds=[0.5,0.7]", *common)
    assert missing.returncode == 1 and "no validate result for split.threshold=[0.7]" in missing.stderr


@pytest.mark.slow
def test_group_classifier_over_two_groups(shared):
    from filelock import FileLock

    art = shared.artifacts  # the grouped active classifier's test builds the same artifact: one of them trains it
    run = lambda *a: subprocess.run(
        [sys.executable, "-m", "aoc.groups", "preset=tiny", f"artifacts_dir={art}", "progress=false", *a],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    missing = run("groups=[foodboxes,mustard_ideal]")
    assert missing.returncode == 1 and "group 'mustard_ideal' has no render artifact" in missing.stderr
    shared("render", group="bottles")
    with FileLock(str(shared.lock)):
        done = run("groups=[foodboxes,bottles]")
    assert done.returncode == 0, done.stderr[-2000:]
    [folder] = list((art / "_groups").glob("*/manifest.json"))
    model = json.loads((folder.parent / "model.json").read_text())
    assert model["classes"] == ["foodboxes", "bottles"]
    assert model["crop"]["crop_scale"] == 1.2 and 0.05 < model["crop"]["radius_m"] < 0.5
    summary = json.loads(folder.read_text())["summary"]
    assert summary["views"] == 2 * 2 * 24 and set(summary["val_per_group"]) == {"foodboxes", "bottles"}
    assert torch.load(folder.parent / "classifier.pt", weights_only=True)["fc.1.weight"].shape == (2, 1280)
    assert "skipped (up to date)" in run("groups=[foodboxes,bottles]").stdout


def test_classifier_at_its_own_view_px_sees_finer_crops_in_validate_and_in_a_step(tiny):
    from aoc_core.active import inference
    from aoc_core.perception import classifier

    runner, out = tiny
    fine = {o.stage: o for o in runner("validate", "classifier.view_px=48")}
    assert fine["render"].key == out["render"].key and fine["classifier"].key != out["classifier"].key
    assert json.loads((fine["classifier"].path / "model.json").read_text())["size"] == 48
    with Image.open(fine["classifier"].path / "inputs.png") as sheet:
        assert sheet.size[0] > 0
    assert json.loads((fine["validate"].path / "metrics.json").read_text())["n"]["all"] > 0
    paths = {k: fine[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    clf = inference.ActiveClassifier.from_artifacts(paths)
    assert (clf.size, clf.net_size, clf.shared) == (32, 48, False)
    f = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    frame = f.frame(f.im_ids[0])
    d = clf.step(frame.rgb, frame.K, frame.R_w2c, frame.t_w2c, frame.object_position())
    seen = bop.crop_square(frame.rgb, clf.last_box, 48)  # the final box, at the classifier's own side
    assert np.allclose(d.probs, classifier.predict(clf.net, seen[None])[0], atol=1e-6)
    with pytest.raises(ValueError, match="net_size"):
        inference.ActiveClassifier.from_artifacts(paths, net_size=4)


def test_twin_batches_show_every_object_at_one_pose_under_one_augmentation(tiny):
    from aoc_core.perception import classifier, classifier_training
    from aoc_core.sim import render

    runner, out = tiny
    twin = {o.stage: o for o in runner("classifier", "classifier.twins=true", "split.threshold=1.0")}
    summary = store.read_manifest(twin["classifier"].path)["summary"]
    assert summary["steps"] == 3 and summary["twin_sets"] > 0 and summary["views_in_no_twin_set"] == 0
    with Image.open(twin["classifier"].path / "inputs.png") as sheet:
        assert sheet.size[0] > 0
    c = make_cfg(runner.artifacts, "classifier.twins=true").classifier
    paths = {k: twin[k].path for k in ("render", "split", "cleanup")}
    listing = [{"name": n} for n in ("strawberry", "blueberry")]
    settings = render.settings_of(paths["render"])
    views = classifier.training_views(paths["render"], paths["split"], paths["cleanup"], listing, c, settings, 0)
    # a pose is held out for both objects or for neither
    for p in np.unique(views.pose):
        at = views.pose == p
        assert at.sum() == 2 and len(set(views.held[at])) == 1
    data = classifier.training_data(views.rgb, views.mask, views.labels, views.pose, True)
    assert len(data) == len(np.unique(views.pose)) and all(np.ptp(views.pose[r]) == 0 for r in data.table)
    # one augmentation per twin set: two identical objects come out identical, and the labels follow
    module = classifier_training.classifier_from_config(c, 2, settings.size, 0)
    item = data[0]
    same = {"rgb": item["rgb"][None, [0, 0]], "mask": item["mask"][None, [0, 0]], "label": item["label"][None]}
    torch.manual_seed(3)
    x = module.make_input(same)
    assert x.shape[0] == 2 and torch.equal(x[0], x[1]) and not torch.equal(x[0], same["rgb"][0, 0])
    assert module.labels_of(same).tolist() == [0, 1]
    batch = torch.utils.data.default_collate([data[0], data[1]])
    assert module.labels_of(batch).tolist() == [0, 0, 1, 1] and module.make_input(batch).shape[0] == 4
    with pytest.raises(ValueError, match="no pose is kept for every object"):
        classifier.training_data(views.rgb[:2], views.mask[:2], np.array([0, 1]), np.array([0, 1]), True)
