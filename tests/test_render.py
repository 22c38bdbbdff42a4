"""Real headless rendering of real meshes."""

import numpy as np
import pytest
from PIL import Image

from aoc_core.sim import geometry, objects, render
from tests.helpers import FACE_COLOURS, FACE_DIRECTIONS, colour_box


@pytest.fixture(scope="module")
def box_renderer(tmp_path_factory):
    folder = tmp_path_factory.mktemp("colour_box")
    path = objects.write_obj(colour_box(), folder)
    r = render.Renderer(path, None, render.RenderSettings(size=64))
    yield r
    r.close()


def _closest_face(rgb: np.ndarray) -> str:
    c = rgb.astype(float) / max(rgb.max(), 1)
    return min(FACE_COLOURS, key=lambda k: np.linalg.norm(c - np.array(FACE_COLOURS[k]) / 255.0))


@pytest.mark.parametrize("face", list(FACE_COLOURS))
def test_camera_on_an_axis_sees_that_face(box_renderer, face):
    R = geometry.look_at_rotation(np.array(FACE_DIRECTIONS[face], float))
    view = box_renderer.render(R)
    assert view.mask[32, 32]
    centre = view.rgb[28:36, 28:36].reshape(-1, 3).mean(0)
    assert _closest_face(centre) == face


def test_object_fills_the_crop_as_configured(box_renderer):
    view = box_renderer.render(geometry.look_at_rotation(np.array([0.3, -1.0, 0.4])))
    ys, xs = np.nonzero(view.mask)
    longer = max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    assert abs(longer - 64 / 1.2) <= 2  # crop side = 1.2 x the longer side of the object's box
    assert abs((xs.min() + xs.max()) / 2 - 31.5) <= 1.5 and abs((ys.min() + ys.max()) / 2 - 31.5) <= 1.5


def test_inplane_step_of_90_degrees_rotates_the_image(box_renderer):
    R0 = geometry.look_at_rotation(np.array([0.4, -1.0, 0.6]))
    a = box_renderer.render(R0)
    b = box_renderer.render(geometry.inplane_rotation(np.pi / 2) @ R0)
    expected = np.rot90(a.rgb, k=-1)  # clockwise, as documented in aoc_core.sim.geometry
    same = np.all(np.abs(b.rgb.astype(int) - expected) <= 8, axis=-1).mean()
    assert same > 0.98
    assert (b.mask == np.rot90(a.mask, k=-1)).mean() > 0.97  # only silhouette pixels may differ
    assert np.all(np.abs(b.rgb.astype(int) - np.rot90(a.rgb, k=1)) <= 8, axis=-1).mean() < 0.9


@pytest.fixture(scope="module")
def mustard_renderer(tmp_path_factory):
    meshes, masks = objects.make_group("mustard", ["classic", "hot"], tex_px=512)
    folder = tmp_path_factory.mktemp("mustard")
    path = objects.write_obj(meshes[0], folder)
    Image.fromarray(masks[0]).save(folder / "diff_mask.png")
    r = render.Renderer(path, folder / "diff_mask.png", render.RenderSettings(size=64))
    yield r
    r.close()


def test_diff_fraction_zero_from_the_back_positive_from_the_front(mustard_renderer):
    for az in np.radians([-30, 0, 30]):
        for el in np.radians([-20, 0, 30]):
            back = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
            assert mustard_renderer.render(geometry.look_at_rotation(back)).diff_fraction == 0.0
            front = back * [1, -1, 1]
            assert mustard_renderer.render(geometry.look_at_rotation(front)).diff_fraction > 0.03


@pytest.mark.slow
def test_one_and_two_workers_give_identical_arrays(tmp_path):
    path = objects.write_obj(colour_box(), tmp_path)
    R, _, _ = geometry.view_grid(6, 2)
    s = render.RenderSettings(size=32)
    one = list(render.render_views(path, None, s, R, workers=1, chunk=4))
    two = list(render.render_views(path, None, s, R, workers=2, chunk=4))
    assert [p["start"] for p in one] == [p["start"] for p in two] == [0, 4, 8]
    for p, q in zip(one, two):
        for key in ("rgb", "mask", "diff_fraction", "K"):
            np.testing.assert_array_equal(p[key], q[key])


def test_printbox_variants_differ_only_in_a_line_of_small_print_on_the_front(tmp_path):
    meshes, masks = objects.make_group("printbox", ["original", "reduced"], tex_px=512)
    a, b = (m.texture.astype(int) for m in meshes)
    differ = np.abs(a - b).max(-1) > 0
    ys, xs = np.nonzero(differ)
    layout = objects._box_layout((0.19, 0.07, 0.26), 512)
    x0, y0, w, h = layout["front"]
    assert differ.any() and (x0 <= xs).all() and (xs < x0 + w).all()  # on the front face alone
    assert (np.ptp(ys) + 1) / h <= 0.06  # one line: about print_height = 0.04 of the box's height
    assert masks[0][differ].all() and masks[0].mean() < 0.01  # the difference mask covers it, and little else
    with pytest.raises(ValueError, match="print_height"):
        objects.printbox("original", tex_px=256, print_height=0.5)
    path = objects.write_obj(meshes[0], tmp_path)
    Image.fromarray(masks[0]).save(tmp_path / "diff_mask.png")
    r = render.Renderer(path, tmp_path / "diff_mask.png", render.RenderSettings(size=64))
    try:  # seen from the front the difference is a sliver of the object: a few pixels
        front = r.render(geometry.look_at_rotation(np.array([0.0, -1.0, 0.0])))
        assert 0 < front.diff_fraction < 0.05
        assert r.render(geometry.look_at_rotation(np.array([0.0, 1.0, 0.0]))).diff_fraction == 0.0
    finally:
        r.close()


def test_a_view_resampled_into_the_group_crop_is_a_render_of_that_crop(box_renderer):
    """The group net's training views (:func:`groups.one_crop`) are the crop a step takes: rendered
    straight into the sphere box, the same object from the same pose looks the same."""
    from aoc_core.data import bop
    from aoc_core.perception import groups

    r, S = box_renderer, 64
    R = geometry.look_at_rotation(np.array([0.4, -1.0, 0.5]))
    view = r.render(R)  # the training crop: the hull's box
    radius = 1.6 * float(np.linalg.norm(r.hull, axis=1).max())  # a larger object in another group
    t = np.array([0.0, 0.0, r.distance])
    box = bop.sphere_box(r.K_full, t, radius, r.s.crop_scale)
    scale = S / (box[2] - box[0])
    K_box = np.array([[r.K_full[0, 0] * scale, 0, 0], [0, r.K_full[1, 1] * scale, 0], [0, 0, 1.0]])
    K_box[:2, 2] = (r.K_full[:2, 2] + 0.5 - box[:2]) * scale - 0.5
    original = r.crop_intrinsics
    r.crop_intrinsics = lambda R_, t_: K_box  # render the step's crop itself
    try:
        step = r.render(R)
    finally:
        r.crop_intrinsics = original
    rgb, mask = groups.one_crop(
        view.rgb[None, None], view.mask[None, None], view.K[None], r.distance, radius, r.s.crop_scale
    )
    rgb, mask = rgb[0, 0], mask[0, 0]
    assert step.mask.sum() < 0.5 * view.mask.sum()  # the object is smaller in the group crop
    iou = (mask & step.mask).sum() / (mask | step.mask).sum()
    assert iou > 0.9, iou
    both = mask & step.mask
    assert np.abs(rgb[both].astype(int) - step.rgb[both].astype(int)).mean() < 12
    shifted = np.roll(step.mask, 3, axis=1)  # a crop 3 px off overlaps much less
    assert (mask & shifted).sum() / (mask | shifted).sum() < iou - 0.1


def _table_scene(seed: int = 3):
    from aoc_core.sim import scene

    box = colour_box()
    rgba = np.concatenate([box.texture, np.full(box.texture.shape[:2] + (1,), 255, np.uint8)], 2)
    model = (box.vertices.astype(np.float32), box.faces.astype(np.uint32), None, box.uv.astype(np.float32), rgba)
    return scene.TableScene(model, scene.CameraModel(160, 120, 150.0, 150.0, 79.5, 59.5), 0.4, (0.01, -0.02), seed)


def test_a_table_frame_is_the_same_picture_whatever_is_left_out_and_however_often_its_pose_is_seen():
    """The online trials picture a pose under several policies, with and without depth; the
    recordings once, with masks. Without masks or depth the rest of the frame is the same to the
    bit, and a pose rendered again (its passes kept) is the picture a fresh scene renders."""
    from aoc_core.sim import scene

    R, t, _, _ = scene.circle_poses(np.array([0.01, -0.02, 0.08]), 0.5, [25, 55], 6)
    fresh = _table_scene()
    whole = fresh.capture(R[0], t[0], np.random.default_rng(5))
    fresh.close()
    tab = _table_scene()
    for i in range(1, scene.SHOTS_KEPT + 3):  # other poses first: the first one's passes pushed out and kept again
        tab.capture(R[i % len(R)], t[i % len(R)], np.random.default_rng(i), masks=False)
    for kwargs in ({"masks": False}, {"masks": False, "depth": True}, {}, {"masks": False}):
        shot = tab.capture(R[0], t[0], np.random.default_rng(5), **kwargs)
        assert set(shot) == {"rgb"} | ({"depth"} if kwargs.get("depth", kwargs.get("masks", True)) else set()) | (
            {"mask", "mask_visib"} if kwargs.get("masks", True) else set()
        )
        for key, value in shot.items():
            assert np.array_equal(value, whole[key]), key
    assert whole["mask"].sum() > 200 and (whole["depth"] > 0).mean() > 0.5  # the object, on the table
    other = tab.capture(R[1], t[1], np.random.default_rng(5))
    assert not np.array_equal(other["rgb"], whole["rgb"])
    tab.close()
