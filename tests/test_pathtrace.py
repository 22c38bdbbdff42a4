"""The path-traced recordings: the same scene and camera as the rasteriser, a different picture."""

import numpy as np
import pytest

from aoc_core.sim import pathtrace, scene
from tests.helpers import colour_box

pytest.importorskip("mitsuba")


def _table(cx: float, cy: float) -> scene.TableScene:
    box = colour_box()
    rgba = np.concatenate([box.texture, np.full(box.texture.shape[:2] + (1,), 255, np.uint8)], 2)
    model = (box.vertices.astype(np.float32), box.faces.astype(np.uint32), None, box.uv.astype(np.float32), rgba)
    return scene.TableScene(
        model, scene.CameraModel(200, 150, 190.0, 190.0, cx, cy), 0.4, (0.01, -0.02), 3, distractors=1
    )


@pytest.mark.parametrize("cx, cy", [(99.5, 74.5), (84.0, 80.0)])  # centred, and a principal point off the centre
def test_path_traced_and_rasterised_masks_agree(cx, cy):
    tab = _table(cx, cy)
    pt = pathtrace.PathTracedScene(tab, np.random.default_rng(0), spp=2)
    R, t, _, _ = scene.circle_poses(tab.center, 0.5, [25, 60], 2, azimuth0_deg=20.0)
    for i in range(len(R)):
        traced = pt.object_mask(R[i], t[i])
        raster = tab.capture(R[i], t[i], np.random.default_rng(i))["mask"]
        assert raster.sum() > 500
        assert (traced & raster).sum() / (traced | raster).sum() >= 0.95
    pt.close()


def test_capture_is_a_complete_frame_unlike_the_rasteriser():
    tab = _table(99.5, 74.5)
    pt = pathtrace.PathTracedScene(tab, np.random.default_rng(0), spp=4)
    R, t, _, _ = scene.circle_poses(tab.center, 0.5, [30], 1)
    shot = pt.capture(R[0], t[0], np.random.default_rng(1))
    again = pt.capture(R[0], t[0], np.random.default_rng(1))
    raster = tab.capture(R[0], t[0], np.random.default_rng(1))
    assert shot["rgb"].shape == (150, 200, 3) and shot["rgb"].dtype == np.uint8
    assert np.array_equal(shot["rgb"], again["rgb"])  # seeded: the same frame twice
    assert np.array_equal(shot["depth"], raster["depth"]) and np.array_equal(shot["mask"], raster["mask"])
    inside = raster["mask"]
    diff = np.abs(shot["rgb"].astype(float) - raster["rgb"].astype(float))
    assert diff[inside].mean() > 5  # another engine's picture of the same object, not a copy
    assert 40 < shot["rgb"][inside].mean() < 230  # auto-exposed: neither black nor white
    pt.close()


@pytest.mark.slow
def test_the_frame_is_the_same_for_any_number_of_render_threads():
    """Threads add samples into the film in the order they finish; the picture must not depend on
    it (a sharded record stage gives the same frames for any number of workers). 12 samples a pixel
    is not a power of two, the case that needs more than one pass."""
    tab = _table(99.5, 74.5)
    R, t, _, _ = scene.circle_poses(tab.center, 0.5, [30], 1)
    frames = []
    for threads in (1, 3, 8):
        pt = pathtrace.PathTracedScene(tab, np.random.default_rng(0), spp=12, threads=threads)
        frames.append(pt.radiance(R[0], t[0], seed=3))
    assert all(np.array_equal(frames[0], f) for f in frames[1:])
    assert frames[0][tab.capture(R[0], t[0], np.random.default_rng(0))["mask"]].mean() > 0.01  # a lit picture
    tab.close()


def test_an_unknown_renderer_is_refused_before_anything_runs(runner):
    with pytest.raises(Exception, match="record.renderer: must be one of pyrender, mitsuba"):
        runner("record", "record.renderer=blender")
    assert not list(runner.artifacts.rglob("manifest.json"))  # no stage ran


def test_record_with_the_path_tracer_writes_the_same_scenes_as_bop(shared):
    import json

    from PIL import Image

    raster = next(o for o in shared("record") if o.stage == "record").path
    traced = next(
        o for o in shared("record", "record.renderer=mitsuba", "record.mitsuba.spp=2") if o.stage == "record"
    ).path
    assert traced != raster
    splits = sorted(p.name for p in (raster / "bop").glob("test_*"))
    assert splits == sorted(p.name for p in (traced / "bop").glob("test_*")) and splits
    for split in splits:
        for folder in sorted((raster / "bop" / split).iterdir()):
            other = traced / "bop" / split / folder.name
            for name in ("scene_camera.json", "scene_gt.json"):  # the same poses, intrinsics and placements
                assert json.loads((folder / name).read_text()) == json.loads((other / name).read_text())
            images = sorted(p.name for p in (folder / "rgb").iterdir())
            assert images == sorted(p.name for p in (other / "rgb").iterdir())
            for sub in ("depth", "mask_visib"):
                assert len(list((other / sub).iterdir())) == len(list((folder / sub).iterdir()))
            a = np.asarray(Image.open(folder / "rgb" / images[0]), float)
            b = np.asarray(Image.open(other / "rgb" / images[0]), float)
            assert a.shape == b.shape and np.abs(a - b).mean() > 3  # another renderer's picture
    assert (traced / "frames.png").is_file() and (traced / "renderers.png").is_file()
    assert not (raster / "renderers.png").exists()


def test_a_camera_with_non_square_pixels_is_refused():
    box = colour_box()
    rgba = np.concatenate([box.texture, np.full(box.texture.shape[:2] + (1,), 255, np.uint8)], 2)
    model = (box.vertices.astype(np.float32), box.faces.astype(np.uint32), None, box.uv.astype(np.float32), rgba)
    tab = scene.TableScene(model, scene.CameraModel(200, 150, 190.0, 200.0, 99.5, 74.5), 0.4)
    with pytest.raises(ValueError, match="square pixels"):
        pathtrace.PathTracedScene(tab, np.random.default_rng(0), spp=1)


def test_active_runs_its_online_trials_on_the_path_tracer_too(shared):
    """record.renderer=mitsuba: the offline replay reads the path-traced recordings and the online
    trials path-trace their views of the same simulated scenes."""
    import csv

    raster = next(o for o in shared("active") if o.stage == "active").path
    traced = next(
        o for o in shared("active", "record.renderer=mitsuba", "record.mitsuba.spp=2") if o.stage == "active"
    ).path
    assert traced != raster

    def trials(folder):
        with open(folder / "trials.csv") as f:
            return list(csv.DictReader(f))

    a, b = trials(raster), trials(traced)
    assert [(r["trial"], r["policy"], r["object"], r["start"]) for r in a] == [
        (r["trial"], r["policy"], r["object"], r["start"]) for r in b
    ]
    first = lambda rows: [r["ambiguities"].split()[0] for r in rows]  # noqa: E731  the start view's ambiguity: another picture
    assert first(a) != first(b)
