"""Reading and writing recordings in the BOP dataset format, and cropping objects from frames.

A BOP split folder holds scenes ``<split>/<scene_id:06d>/`` with ``scene_camera.json``
(per image: ``cam_K`` 3x3 row-major, ``depth_scale`` in mm per unit, ``cam_R_w2c`` and
``cam_t_w2c`` in mm), ``scene_gt.json`` (per image: a list of ``obj_id``, ``cam_R_m2c``,
``cam_t_m2c`` in mm), optional ``scene_gt_info.json``, and the images ``rgb/<im_id:06d>.png``
(or ``.jpg``), ``depth/<im_id:06d>.png`` (uint16) and ``mask[_visib]/<im_id:06d>_<gt:06d>.png``.
See https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md.

Here translations are returned in metres. Rotations follow :mod:`aoc_core.sim.geometry` (OpenCV
camera axes), the same as BOP's ``cam_R_m2c``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aoc_core.sim import geometry


class BopError(ValueError):
    """A BOP folder is missing a file or holds a value of the wrong shape; says which."""


@dataclass
class Annotation:
    obj_id: int
    R_m2c: np.ndarray  # (3, 3)
    t_m2c: np.ndarray  # (3,) metres


@dataclass
class Frame:
    scene: Path
    im_id: int
    rgb: np.ndarray  # (H, W, 3) uint8
    K: np.ndarray  # (3, 3)
    R_w2c: np.ndarray | None  # (3, 3), None when the recording has no world frame
    t_w2c: np.ndarray | None  # (3,) metres
    gt: list[Annotation] = field(default_factory=list)
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 = no measurement

    def camera_in_world(self) -> tuple[np.ndarray, np.ndarray]:
        """The camera-to-world rotation and the camera centre in the world, ``(3, 3), (3,)``."""
        if self.R_w2c is None:
            raise BopError(f"{self.scene}: image {self.im_id} has no cam_R_w2c/cam_t_w2c")
        return self.R_w2c.T, -self.R_w2c.T @ self.t_w2c

    def object_position(self, j: int = 0) -> np.ndarray:
        """The centre of the ``j``-th annotated object in the world, ``(3,)`` metres."""
        R_c2w, centre = self.camera_in_world()
        return R_c2w @ self.gt[j].t_m2c + centre


IMAGES = ("rgb", "depth", "mask", "mask_visib")  # the image folders of a scene


def scene_folder(root: Path, split: str, scene_id: int) -> Path:
    """``<root>/<split>/<scene_id:06d>``: one scene of a BOP dataset."""
    return Path(root) / split / f"{int(scene_id):06d}"


def image_name(im_id: int, gt: int | None = None, ext: str = ".png") -> str:
    """``<im_id:06d>.png``, or ``<im_id:06d>_<gt:06d>.png`` for a mask of annotation ``gt``."""
    return f"{int(im_id):06d}{'' if gt is None else f'_{int(gt):06d}'}{ext}"


def model_name(obj_id: int) -> str:
    """``obj_<obj_id:06d>.ply``, a model under ``models/``."""
    return f"obj_{int(obj_id):06d}.ply"


def _fast_png(cv2) -> list[int]:
    """PNG settings for camera frames: every row filtered by its left neighbour and Huffman coding
    alone. Sensor noise leaves deflate's string matching little to find: on 640 x 480 recordings
    this wrote a colour frame in a third of the time of level 1, and smaller (the same pixels: PNG
    is lossless)."""
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV 4.11 and later
        png += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]
    return png


def write_frame(
    folder: Path, im_id: int, rgb: np.ndarray, depth: np.ndarray, masks: dict[str, list[np.ndarray]]
) -> None:
    """One frame into a scene folder: ``rgb (H, W, 3) uint8``, ``depth (H, W) uint16`` (mm, or the
    camera's depth_scale) and per mask kind (``mask``, ``mask_visib``) one bool image per annotation."""
    import cv2

    for sub in IMAGES:
        (Path(folder) / sub).mkdir(parents=True, exist_ok=True)
    png = _fast_png(cv2)
    cv2.imwrite(str(Path(folder) / "rgb" / image_name(im_id)), rgb[..., ::-1], png)
    cv2.imwrite(str(Path(folder) / "depth" / image_name(im_id)), depth, png)
    for kind, per_gt in masks.items():
        for g, m in enumerate(per_gt):
            cv2.imwrite(str(Path(folder) / kind / image_name(im_id, g)), m.astype(np.uint8) * 255)


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise BopError(f"{path}: missing (every BOP scene needs scene_camera.json and scene_gt.json)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BopError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise BopError(f"{path}: expected an object keyed by image id, got a JSON {type(data).__name__}")
    for key, value in data.items():
        if not key.isdigit():
            raise BopError(f"{path}: key {key!r} is not an image id")
        if "camera" in path.name and not isinstance(value, dict):
            raise BopError(f"{path}[{key}]: expected an object with cam_K, got a JSON {type(value).__name__}")
    return data


def _matrix(value, shape: tuple, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise BopError(f"{where}: expected {int(np.prod(shape))} numbers, got {value!r}") from None
    if a.size != int(np.prod(shape)):
        raise BopError(f"{where}: expected {int(np.prod(shape))} numbers for a {shape} array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise BopError(f"{where}: expected finite numbers, got {a.ravel().tolist()}")
    return a.reshape(shape)


def _read_image(path: Path):
    """The image at ``path``, loaded whole, or a :class:`BopError` naming the file (empty, cut short)."""
    from PIL import Image

    try:
        im = Image.open(path)
        im.load()
        return im
    except (OSError, SyntaxError, ValueError) as e:
        raise BopError(f"{path}: not a readable image ({e})") from e


class BopScene:
    """One scene folder; ``frames()`` yields its images with camera and object poses."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise BopError(f"{self.folder}: not a folder")
        cams = _load_json(self.folder / "scene_camera.json")
        gts = _load_json(self.folder / "scene_gt.json")
        self.camera, self.gt = {}, {}
        for key, cam in cams.items():
            where = f"{self.folder / 'scene_camera.json'}[{key}]"
            if "cam_K" not in cam:
                raise BopError(f"{where}: no cam_K")
            K = _matrix(cam["cam_K"], (3, 3), where + ".cam_K")
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise BopError(f"{where}.cam_K: fx and fy must be > 0, got {K.ravel().tolist()}")
            entry = {
                "K": K,
                "depth_scale": float(cam.get("depth_scale", 1.0)),
            }
            if "cam_R_w2c" in cam:
                entry["R_w2c"] = _matrix(cam["cam_R_w2c"], (3, 3), where + ".cam_R_w2c")
                entry["t_w2c"] = _matrix(cam.get("cam_t_w2c"), (3,), where + ".cam_t_w2c") / 1000.0
            self.camera[int(key)] = entry
        for key, anns in gts.items():
            where = f"{self.folder / 'scene_gt.json'}[{key}]"
            if not isinstance(anns, list):
                raise BopError(f"{where}: expected a list of annotations")
            out = []
            for j, a in enumerate(anns):
                if not isinstance(a, dict):
                    raise BopError(f"{where}[{j}]: expected an object with obj_id, cam_R_m2c, cam_t_m2c, got {a!r}")
                for k in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
                    if k not in a:
                        raise BopError(f"{where}[{j}]: no {k}")
                if isinstance(a["obj_id"], bool) or not str(a["obj_id"]).lstrip("-").isdigit():
                    raise BopError(f"{where}[{j}].obj_id: expected an integer, got {a['obj_id']!r}")
                t = _matrix(a["cam_t_m2c"], (3,), f"{where}[{j}].cam_t_m2c") / 1000.0
                if t[2] <= 0:  # it would be cropped from a mirrored projection and counted
                    raise BopError(f"{where}[{j}].cam_t_m2c: the object is behind the camera (z = {t[2]:.3f} m)")
                out.append(Annotation(int(a["obj_id"]), _matrix(a["cam_R_m2c"], (3, 3), f"{where}[{j}].cam_R_m2c"), t))
            self.gt[int(key)] = out
        missing = sorted(set(self.gt) - set(self.camera))
        if missing:
            raise BopError(f"{self.folder}: images {missing[:5]} have ground truth but no entry in scene_camera.json")
        self.im_ids = sorted(self.camera)

    def image_path(self, im_id: int, kind: str = "rgb") -> Path:
        for ext in (".png", ".jpg", ".tif"):
            p = self.folder / kind / image_name(im_id, ext=ext)
            if p.is_file():
                return p
        raise BopError(f"{self.folder / kind}: no image {im_id:06d}.png/.jpg")

    def mask_path(self, im_id: int, gt: int, kind: str = "mask_visib") -> Path:
        return self.folder / kind / image_name(im_id, gt)

    def frame(self, im_id: int, depth: bool = False) -> Frame:

        cam = self.camera[im_id]
        rgb = np.asarray(_read_image(self.image_path(im_id)).convert("RGB"))
        d = None
        if depth:
            d = np.asarray(_read_image(self.image_path(im_id, "depth")), dtype=np.float32) * cam["depth_scale"] / 1000.0
            if d.shape != rgb.shape[:2]:
                raise BopError(f"{self.folder}: depth {im_id:06d} is {d.shape}, rgb is {rgb.shape[:2]}")
        return Frame(self.folder, im_id, rgb, cam["K"], cam.get("R_w2c"), cam.get("t_w2c"), self.gt.get(im_id, []), d)

    def frames(self, depth: bool = False) -> Iterator[Frame]:
        for im_id in self.im_ids:
            yield self.frame(im_id, depth)


def scenes(split_folder: Path) -> list[BopScene]:
    """Every scene (six-digit folder) of a BOP split folder, in id order."""
    split_folder = Path(split_folder)
    if not split_folder.is_dir():
        raise BopError(f"{split_folder}: BOP split folder not found")
    found = [BopScene(p) for p in sorted(split_folder.iterdir()) if p.is_dir() and p.name.isdigit()]
    if not found:
        raise BopError(f"{split_folder}: no scene folders (six-digit names such as 000001/)")
    return found


# ---------------------------------------------------------------------------- writing
def _flat(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def camera_entry(K, R_w2c, t_w2c_m, depth_scale: float = 1.0) -> dict:
    return {
        "cam_K": _flat(K),
        "cam_R_w2c": _flat(R_w2c),
        "cam_t_w2c": _flat(np.asarray(t_w2c_m) * 1000.0),
        "depth_scale": depth_scale,
    }


def gt_entry(obj_id: int, R_m2c, t_m2c_m) -> dict:
    return {"obj_id": int(obj_id), "cam_R_m2c": _flat(R_m2c), "cam_t_m2c": _flat(np.asarray(t_m2c_m) * 1000.0)}


def gt_info(mask: np.ndarray, visib: np.ndarray) -> dict:
    """One object's ``scene_gt_info.json`` entry from its full and its visible mask."""

    def bbox(m):
        ys, xs = np.nonzero(m)
        return (
            [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]
            if len(xs)
            else [-1, -1, -1, -1]
        )

    n_all, n_vis = int(mask.sum()), int(visib.sum())
    return {
        "bbox_obj": bbox(mask),
        "bbox_visib": bbox(visib),
        "px_count_all": n_all,
        "px_count_visib": n_vis,
        "visib_fract": n_vis / n_all if n_all else 0.0,
    }


def write_camera(root: Path, cam) -> None:
    """A dataset's ``camera.json`` from a camera model (``fx fy cx cy width height``)."""
    (root / "camera.json").write_text(
        json.dumps(
            {
                "cx": cam.cx,
                "cy": cam.cy,
                "fx": cam.fx,
                "fy": cam.fy,
                "width": cam.width,
                "height": cam.height,
                "depth_scale": 1.0,
            },
            indent=1,
        )
    )


def write_json(path: Path, obj) -> None:
    Path(path).write_text(json.dumps({str(k): v for k, v in obj.items()}, indent=1) + "\n")


# ---------------------------------------------------------------------------- cropping
def box_from_pose(
    K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, points: np.ndarray, crop_scale: float
) -> np.ndarray:
    """The square ``(x0, y0, x1, y1)`` of :func:`projected_square`: the same crop as the training
    renders (:meth:`aoc_core.sim.render.Renderer.crop_intrinsics`)."""
    return square_box(np.concatenate(geometry.projected_bounds(K, R_m2c, t_m2c, points)), crop_scale)


SPHERE_SHARE = 0.8  # a first guess: an object's silhouette is smaller than its bounding sphere's


def sphere_box(K: np.ndarray, t_obj_cam: np.ndarray, radius: float, crop_scale: float) -> np.ndarray:
    """A first square around an object of bounding-sphere ``radius`` at ``t_obj_cam`` (camera
    frame), before its orientation is known (:meth:`ActiveClassifier.crop` then takes the box of its hull)."""
    z = t_obj_cam[2]
    c = (K[:2, :2] @ t_obj_cam[:2]) / z + K[:2, 2] + 0.5
    half = crop_scale * K[0, 0] * radius / z * SPHERE_SHARE
    return np.array([c[0] - half, c[1] - half, c[0] + half, c[1] + half])


def box_from_mask(mask: np.ndarray, crop_scale: float) -> np.ndarray:
    """The square around a binary mask's bounding box, ``crop_scale`` times its longer side."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("empty mask: nothing to crop")
    return square_box(np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float), crop_scale)


def square_box(box: np.ndarray, crop_scale: float) -> np.ndarray:
    """The square with the centre of ``box (x0, y0, x1, y1)``, ``crop_scale`` times its longer side."""
    lo, hi = np.asarray(box[:2], float), np.asarray(box[2:], float)
    side = crop_scale * float((hi - lo).max())
    c = (lo + hi) / 2
    return np.array([c[0] - side / 2, c[1] - side / 2, c[0] + side / 2, c[1] + side / 2])


def crop_square(rgb: np.ndarray, box: np.ndarray, size: int, fill: int = 0) -> np.ndarray:
    """``(size, size, 3) uint8``: the ``box`` of ``rgb`` resampled (area-averaged when shrinking);
    parts of the box outside the frame are ``fill``."""
    from PIL import Image

    x0, y0, x1, y1 = (int(round(v)) for v in box)
    h, w = rgb.shape[:2]
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"crop box {[x0, y0, x1, y1]} is empty")
    if max(x1 - x0, y1 - y0) > CANVAS_LIMIT * max(h, w, size):
        return _crop_far_outside(rgb, (x0, y0, x1, y1), size, fill)
    canvas = np.full((y1 - y0, x1 - x0, 3), fill, np.uint8)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 > sx0 and sy1 > sy0:
        canvas[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = rgb[sy0:sy1, sx0:sx1]
    return np.array(
        Image.fromarray(canvas).resize((size, size), Image.BOX if canvas.shape[0] > size else Image.BILINEAR)
    )


CANVAS_LIMIT = 4  # a box side up to this many frames is cropped exactly; a larger one scaled first


def _crop_far_outside(rgb: np.ndarray, box: tuple, size: int, fill: int) -> np.ndarray:
    """:func:`crop_square` of a box far larger than the frame, in memory of the frame's size: the
    visible part of the frame shrunk to where it lands in the ``size`` crop, the rest ``fill``."""
    from PIL import Image

    x0, y0, x1, y1 = box
    h, w = rgb.shape[:2]
    out = np.full((size, size, 3), fill, np.uint8)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if sx1 <= sx0 or sy1 <= sy0:
        return out
    fx, fy = size / (x1 - x0), size / (y1 - y0)
    ox0, oy0 = int(np.floor((sx0 - x0) * fx)), int(np.floor((sy0 - y0) * fy))
    ox1, oy1 = max(int(np.ceil((sx1 - x0) * fx)), ox0 + 1), max(int(np.ceil((sy1 - y0) * fy)), oy0 + 1)
    part = Image.fromarray(np.ascontiguousarray(rgb[sy0:sy1, sx0:sx1])).resize((ox1 - ox0, oy1 - oy0), Image.BOX)
    out[oy0:oy1, ox0:ox1] = np.asarray(part)
    return out


# A detector takes a frame and an annotation (which object to look for, where it is known to be)
# and returns a crop box; swap in a learned detector by passing another callable.
Detector = Callable[[Frame, Annotation], np.ndarray]


def known_pose_detector(points: dict[int, np.ndarray], crop_scale: float) -> Detector:
    """The crop from the object's known pose, as in the paper's recorded tests. ``points``: per
    obj_id, model points in metres (the convex hull of the mesh)."""

    def detect(frame: Frame, ann: Annotation) -> np.ndarray:
        if ann.obj_id not in points:
            raise BopError(
                f"{frame.scene}: image {frame.im_id} shows obj_id {ann.obj_id}, which no object of the group has"
            )
        return box_from_pose(frame.K, ann.R_m2c, ann.t_m2c, points[ann.obj_id], crop_scale)

    return detect


def view_direction(R_m2c: np.ndarray, t_m2c: np.ndarray) -> np.ndarray:
    """The unit direction from the object's centre to the camera, in the object's frame."""
    c = -R_m2c.T @ t_m2c
    return c / np.linalg.norm(c)
