"""The BOP reader on a scene written by hand (JSON + PNG, as another tool would), and its errors."""

import json

import numpy as np
import pytest
from PIL import Image

from aoc_core.data import bop

K = [600.0, 0.0, 319.5, 0.0, 600.0, 239.5, 0.0, 0.0, 1.0]  # principal point at the centre of 640 x 480
R_M2C = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera above the object, looking down


def write_scene(folder, n_images=2, depth=True):
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    cams, gts = {}, {}
    for i in range(n_images):
        img = np.zeros((480, 640, 3), np.uint8)
        img[200:280, 280:360] = (200, 30, 30)  # the "object": an 80 x 80 px red square
        Image.fromarray(img).save(folder / "rgb" / f"{i:06d}.png")
        if depth:
            d = np.zeros((480, 640), np.uint16)
            d[200:280, 280:360] = 4000  # 0.4 m at depth_scale 0.1
            Image.fromarray(d).save(folder / "depth" / f"{i:06d}.png")
        cams[str(i)] = {
            "cam_K": K,
            "depth_scale": 0.1,
            "cam_R_w2c": np.eye(3).ravel().tolist(),
            "cam_t_w2c": [0, 0, 500.0 + i],
        }
        gts[str(i)] = [{"obj_id": 3, "cam_R_m2c": R_M2C.ravel().tolist(), "cam_t_m2c": [0.0, 0.0, 400.0]}]
    (folder / "scene_camera.json").write_text(json.dumps(cams))
    (folder / "scene_gt.json").write_text(json.dumps(gts))
    return folder


def test_reads_a_hand_written_scene(tmp_path):
    write_scene(tmp_path / "test" / "000007")
    [scene] = bop.scenes(tmp_path / "test")
    frames = list(scene.frames(depth=True))
    assert [f.im_id for f in frames] == [0, 1]
    f = frames[1]
    assert f.rgb.shape == (480, 640, 3) and tuple(f.rgb[240, 320]) == (200, 30, 30)
    np.testing.assert_allclose(f.K, np.array(K).reshape(3, 3))
    np.testing.assert_allclose(f.t_w2c, [0, 0, 0.501])  # mm -> m
    assert f.depth[240, 320] == pytest.approx(0.4) and f.depth[0, 0] == 0
    [ann] = f.gt
    assert ann.obj_id == 3 and np.allclose(ann.t_m2c, [0, 0, 0.4]) and np.allclose(ann.R_m2c, R_M2C)
    _, centre = f.camera_in_world()
    np.testing.assert_allclose(centre, [0, 0, -0.501])
    np.testing.assert_allclose(bop.view_direction(ann.R_m2c, ann.t_m2c), [0, 0, 1])  # the camera is above


def test_crop_from_the_known_pose_frames_the_object(tmp_path):
    write_scene(tmp_path / "000000", n_images=1, depth=False)
    frame = bop.BopScene(tmp_path / "000000").frame(0)
    ann = frame.gt[0]
    h = 40 * 0.4 / 600  # a square of side 2h at 0.4 m covers 80 px at f = 600
    points = np.array([[x, y, 0.0] for x in (-h, h) for y in (-h, h)])
    box = bop.known_pose_detector({3: points}, crop_scale=1.0)(frame, ann)
    np.testing.assert_allclose(box, [280, 200, 360, 280], atol=1e-6)
    crop = bop.crop_square(frame.rgb, box, 32)
    assert crop.shape == (32, 32, 3) and (crop.reshape(-1, 3) == (200, 30, 30)).all()
    wide = bop.crop_square(frame.rgb, bop.box_from_mask(frame.rgb[..., 0] > 0, 2.0), 32)
    assert tuple(wide[16, 16]) == (200, 30, 30) and tuple(wide[0, 0]) == (0, 0, 0)
    edge = bop.crop_square(frame.rgb, np.array([-40.0, -40, 40, 40]), 16, fill=7)  # half outside the frame
    assert (edge[:8, :8] == 7).all() and (edge[8:, 8:] == 0).all()
    with pytest.raises(bop.BopError, match="obj_id 3"):
        bop.known_pose_detector({1: points}, 1.0)(frame, ann)


@pytest.mark.parametrize(
    "break_it, message",
    [
        (lambda d: (d / "scene_gt.json").unlink(), "scene_gt.json: missing"),
        (lambda d: (d / "scene_camera.json").write_text("{not json"), "not valid JSON"),
        (
            lambda d: _edit(d / "scene_camera.json", lambda c: c["0"].update(cam_K=[1, 2, 3, 4, 5, 6, 7, 8])),
            r"cam_K: expected 9 numbers",
        ),
        (lambda d: _edit(d / "scene_gt.json", lambda g: g["1"][0].pop("obj_id")), r"\[1\]\[0\]: no obj_id"),
        (
            lambda d: _edit(d / "scene_gt.json", lambda g: g["0"][0].update(cam_t_m2c=[1, 2])),
            "cam_t_m2c: expected 3 numbers",
        ),
        (
            lambda d: _edit(d / "scene_camera.json", lambda c: c.pop("1")),
            r"images \[1\] have ground truth but no entry",
        ),
        (lambda d: _edit(d / "scene_camera.json", lambda c: c["0"].update(cam_K=[0] * 9)), r"\[0\].cam_K: fx and fy"),
        (lambda d: _edit(d / "scene_gt.json", lambda g: g.update({"0": [5]})), r"\[0\]\[0\]: expected an object"),
        (
            lambda d: _edit(d / "scene_gt.json", lambda g: g["0"][0].update(obj_id="abc")),
            r"obj_id: expected an integer",
        ),
        (lambda d: _edit(d / "scene_gt.json", lambda g: g["0"][0].update(cam_t_m2c=[0, 0, float("nan")])), "finite"),
        (lambda d: _edit(d / "scene_gt.json", lambda g: g["0"][0].update(cam_t_m2c=[0, 0, -500])), "behind the camera"),
    ],
)
def test_malformed_scene_gives_a_clear_error(tmp_path, break_it, message):
    folder = write_scene(tmp_path / "000001", depth=False)
    break_it(folder)
    with pytest.raises(bop.BopError, match=message):
        bop.BopScene(folder)


@pytest.mark.parametrize("cut", [0, 100], ids=["empty", "truncated"])
def test_an_empty_or_cut_image_is_named(tmp_path, cut):
    folder = write_scene(tmp_path / "000001", depth=False)
    png = folder / "rgb" / "000000.png"
    png.write_bytes(png.read_bytes()[:cut])
    with pytest.raises(bop.BopError, match=f"{png}: not a readable image"):
        bop.BopScene(folder).frame(0)


def test_missing_image_and_depth_are_named(tmp_path):
    folder = write_scene(tmp_path / "000001", depth=False)
    (folder / "rgb" / "000001.png").unlink()
    scene = bop.BopScene(folder)
    scene.frame(0)
    with pytest.raises(bop.BopError, match=r"rgb: no image 000001"):
        scene.frame(1)
    with pytest.raises(bop.BopError, match=r"depth: no image 000000"):
        scene.frame(0, depth=True)
    with pytest.raises(bop.BopError, match="no scene folders"):
        bop.scenes(folder / "rgb")


def _edit(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
