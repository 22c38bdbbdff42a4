"""Simulated robot-camera recordings: an object standing on a textured table, seen along circles.

A :class:`TableScene` holds one placement of one object (plus optional distractor boxes) under
one room light; :meth:`TableScene.capture` renders a full RGB-D frame from a world camera pose,
with sensor noise, and the object's full and visible masks. World frame: the table top is
``z = 0``, +Z up. Object frame: the group's cleaned model (metres, centred on its bbox, +Z up).
Camera poses are world-to-camera ``R_w2c, t_w2c`` in OpenCV axes, as in BOP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aoc_core.data import artifacts
from aoc_core.sim import backgrounds, geometry, render


@dataclass(frozen=True)
class CameraModel:
    """A pinhole colour camera; the defaults are a RealSense D415 at 640 x 480."""

    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float = 319.5
    cy: float = 239.5

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def look_at_w2c(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``R (3, 3), t (3,)`` of a camera at ``eye`` looking at ``target``, no roll
    (:func:`aoc_core.sim.geometry.look_at_rotation`, the world being the object's frame)."""
    eye = np.asarray(eye, float)
    R = geometry.look_at_rotation(eye - np.asarray(target, float), up)
    return R, -R @ eye


def circle_poses(center: np.ndarray, radius: float, elevations_deg, n_azimuths: int, azimuth0_deg: float = 0.0):
    """Camera poses on circles of constant elevation around ``center``, all looking at it.

    Returns ``R_w2c (N, 3, 3)``, ``t_w2c (N, 3)``, ``elevation_deg (N,)``, ``azimuth_deg (N,)``,
    circle by circle, azimuths counter-clockwise seen from above.
    """
    Rs, ts, els, azs = [], [], [], []
    for el in elevations_deg:
        for k in range(n_azimuths):
            az = azimuth0_deg + 360.0 * k / n_azimuths
            e, a = np.radians(el), np.radians(az)
            eye = np.asarray(center) + radius * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            R, t = look_at_w2c(eye, center)
            Rs.append(R), ts.append(t), els.append(el), azs.append(az % 360.0)
    return np.stack(Rs), np.stack(ts), np.array(els, float), np.array(azs, float)


def rot_z(yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


_TABLE_PHOTOS = ("brick", "grass", "gravel", "coffee", "immunohistochemistry")


def table_image(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A table-top texture ``(256, 256, 3) uint8``: a scikit-image photograph, a procedural
    colour field, or either (``mixed``)."""
    from PIL import Image

    if kind not in ("skimage", "procedural", "mixed"):
        raise ValueError(f"record.table_texture must be skimage, procedural or mixed, got {kind!r}")
    if kind == "skimage" or (kind == "mixed" and rng.random() < 0.5):
        import skimage.data

        for name in rng.permutation(_TABLE_PHOTOS):
            try:
                img = backgrounds._rgb(getattr(skimage.data, name)())
                return np.asarray(Image.fromarray(img).resize((256, 256), Image.BILINEAR))
            except Exception:  # not on disk in this scikit-image: never download
                continue
    return backgrounds.procedural(1, 256, int(rng.integers(1 << 30)))[0]


def sensor_noise(color: np.ndarray, rng: np.random.Generator, noise_std: float, blur_sigma: float) -> np.ndarray:
    """A camera's look: random exposure gain, slight defocus blur, Gaussian pixel noise."""
    import cv2

    img = color.astype(np.float32) * rng.uniform(0.9, 1.1)
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    img += rng.normal(0.0, 255.0 * noise_std, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _box(size) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import trimesh

    box = trimesh.creation.box(extents=size)
    box = trimesh.graph.smooth_shade(box, angle=np.radians(30))
    v = np.asarray(box.vertices, np.float32)
    n = np.asarray(box.vertex_normals, np.float32)
    uv = ((v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], 0).clip(1e-9)).astype(np.float32)  # top-down projection
    return v, np.asarray(box.faces, np.uint32), n, uv


SHOTS_KEPT = 8  # poses whose render passes a scene keeps (an online trial visits fewer; a recording, each once)


class TableScene:
    """One object on a table, optional distractors, one light; render it from any camera pose."""

    def __init__(
        self,
        model: tuple,
        camera: CameraModel,
        yaw_rad: float,
        offset_xy=(0.0, 0.0),
        seed: int = 0,
        table_m: float = 1.6,
        light_intensity=(2.0, 8.0),
        ambient=(0.2, 0.45),
        distractors: int = 0,
        table_texture: str = "mixed",
    ):
        """``model``: ``(vertices (V, 3) metres in the object frame, faces, normals, uv, rgba)``."""
        pyrender = render._import_pyrender()
        self.pyrender, self.camera_model = pyrender, camera
        rng = np.random.default_rng(seed)
        v, f, n, uv, rgba = model
        lo, hi = v.min(0), v.max(0)
        self.R_w2o = rot_z(yaw_rad)  # object-to-world rotation (the object stands upright)
        self.t_w2o = np.array([offset_xy[0], offset_xy[1], -lo[2]])  # its bottom rests on z = 0
        self.center = self.t_w2o + self.R_w2o @ ((lo + hi) / 2)
        bg = np.concatenate([rng.uniform(0.25, 0.85) * np.ones(3) * rng.uniform(0.85, 1.15, 3), [1.0]]).clip(0, 1)
        self.scene = pyrender.Scene(bg_color=bg, ambient_light=[rng.uniform(*ambient)] * 3)
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = self.R_w2o, self.t_w2o
        self.object_node = self.scene.add(render.textured_mesh(pyrender, v, f, uv, rgba, n, roughness=0.8), pose=pose)
        # the table: a textured square at z = 0, texture tiled a few times
        tex = table_image(table_texture, rng)
        h = table_m / 2
        tv = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], np.float32)
        tf = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
        tuv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32) * 3
        tn = np.tile(np.array([[0, 0, 1]], np.float32), (4, 1))
        self.other_nodes = [self.scene.add(render.textured_mesh(pyrender, tv, tf, tuv, tex, tn, roughness=0.8))]
        for _ in range(distractors):  # boxes of random size and texture, 0.2-0.4 m from the object
            size = rng.uniform(0.03, 0.1, 3)
            bv, bf, bn, buv = _box(size)
            r, a = rng.uniform(0.2, 0.4), rng.uniform(0, 2 * np.pi)
            bp = np.eye(4)
            bp[:3, :3] = rot_z(rng.uniform(0, np.pi))
            bp[:3, 3] = [self.center[0] + r * np.cos(a), self.center[1] + r * np.sin(a), size[2] / 2]
            btex = backgrounds.procedural(1, 64, int(rng.integers(1 << 30)))[0]
            self.other_nodes.append(
                self.scene.add(render.textured_mesh(pyrender, bv, bf, buv, btex, bn, roughness=0.8), pose=bp)
            )
        # one room light from the upper hemisphere
        el, az = np.radians(rng.uniform(35, 80)), rng.uniform(0, 2 * np.pi)
        direction = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # where the light travels
        lp = np.eye(4)
        z = -direction  # pyrender lights shine along their -Z
        x = np.cross([0, 0, 1.0], z)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0, 0])
        lp[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        self.scene.add(pyrender.DirectionalLight(intensity=rng.uniform(*light_intensity)), pose=lp)
        c = camera
        self.cam = pyrender.IntrinsicsCamera(c.fx, c.fy, c.cx + 0.5, c.cy + 0.5, znear=0.02, zfar=10.0)
        self.cam_node = self.scene.add(self.cam, pose=np.eye(4))
        self._shots: dict = {}  # the last few poses' colour and depth passes: a pose seen again is not rendered again

    def _render(self, R_w2c: np.ndarray, t_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The colour and depth of one pose, before any noise. The online trials picture a pose under
        several policies, with and without depth; the rasteriser gives the same pixels each time."""
        key = (np.asarray(R_w2c, float).tobytes(), np.asarray(t_w2c, float).tobytes())
        if key not in self._shots:
            self.scene.set_pose(self.cam_node, render.camera_pose_gl(R_w2c, t_w2c))
            r = render.offscreen(self.camera_model.width, self.camera_model.height)
            if len(self._shots) >= SHOTS_KEPT:
                del self._shots[next(iter(self._shots))]  # the oldest
            color, depth = r.render(self.scene)
            color.setflags(write=False), depth.setflags(write=False)  # kept: nothing may change them
            self._shots[key] = color, depth
        return self._shots[key]

    def object_pose_in_camera(self, R_w2c: np.ndarray, t_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``cam_R_m2c, cam_t_m2c`` (metres) of the object for a world-to-camera pose."""
        return R_w2c @ self.R_w2o, R_w2c @ self.t_w2o + t_w2c

    def capture(
        self,
        R_w2c: np.ndarray,
        t_w2c: np.ndarray,
        rng: np.random.Generator,
        noise_std: float = 0.02,
        blur_sigma: float = 0.6,
        depth_noise: float = 0.003,
        masks: bool = True,
        depth: bool | None = None,
    ) -> dict:
        """One frame: ``rgb (H, W, 3) uint8`` with noise, ``depth (H, W) uint16`` mm (0 = none),
        ``mask`` and ``mask_visib (H, W) bool`` of the object. ``masks=False``: no masks (one render
        pass, not two); ``depth`` (default: as ``masks``): the depth image too. Whatever is left out,
        the rest is the same picture, to the bit (``rng`` is drawn in the same order)."""
        pyrender = self.pyrender
        color, scene_depth = self._render(R_w2c, t_w2c)
        out = {"rgb": sensor_noise(color, rng, noise_std, blur_sigma)}
        if masks if depth is None else depth:
            d = scene_depth + rng.normal(0.0, 1.0, scene_depth.shape).astype(np.float32) * depth_noise * scene_depth**2
            d[(scene_depth <= 0) | (rng.random(scene_depth.shape) < 0.01)] = 0.0  # holes
            out["depth"] = np.round(d * 1000.0).clip(0, 65535).astype(np.uint16)
        if masks:
            self.scene.set_pose(self.cam_node, render.camera_pose_gl(R_w2c, t_w2c))
            for node in self.other_nodes:
                node.mesh.is_visible = False
            r = render.offscreen(self.camera_model.width, self.camera_model.height)
            obj_depth = r.render(self.scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
            for node in self.other_nodes:
                node.mesh.is_visible = True
            out["mask"] = obj_depth > 0
            out["mask_visib"] = out["mask"] & (np.abs(scene_depth - obj_depth) < 1e-3)
        return out

    def close(self) -> None:
        self._shots.clear()
        self.scene.clear()


def camera_from(c) -> CameraModel:
    """The recording camera of the ``record.camera`` config (a mapping)."""
    return CameraModel(*(c[k] for k in ("width", "height", "fx", "fy", "cx", "cy")))


def source_model(objects_dir, cleanup_dir, name: str, use: str):
    """The mesh recorded, by the ``record`` stage and by the ``active`` stage's online trials: the
    source file (``use=source``) or the cleaned one, in the cleaned model's frame (metres, centred
    on the bbox)."""
    if use == "clean":
        return render.load_textured(artifacts.mesh_file(cleanup_dir, name))
    if use != "source":
        raise ValueError(f"record.mesh must be 'source' or 'clean', got {use!r}")
    scale = artifacts.meshes(cleanup_dir)[name]["scale_to_m"]
    v, f, n, uv, rgba = render.load_textured(artifacts.mesh_file(objects_dir, name))
    v = v * np.float32(scale)
    v -= (v.min(0) + v.max(0)) / 2
    return v, f, n, uv, rgba
