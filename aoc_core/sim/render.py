"""Headless rendering of textured meshes into tight square crops.

One :class:`Renderer` per process holds one ``pyrender.OffscreenRenderer`` and reuses it for
every view (a new renderer per frame is ~50x slower). Instead of rendering a large frame and
cropping it, the crop is rendered directly: the camera's intrinsics are those of the crop of a
virtual full-frame camera (``full_px`` square, vertical field of view ``yfov``) around the
object's projected bounding box, ``crop_scale`` times its longer side. That gives the same pixels
as crop + resize without the resampling loss, and is much faster.

Besides colour, every render returns the object mask and which visible pixels show the group's
*difference mask* (texels that differ between the objects of a group): the mask is carried in the
texture's alpha channel (255 = differs, 0 = the same in every object, like the background), which
pyrender writes to the alpha of an RGBA render without affecting the colour of an opaque
material. Anti-aliasing at silhouettes mixes alpha with the background's 0, so it can only hide a
difference texel, never invent one.

Intrinsics ``K`` follow OpenCV (pixel centres at integer coordinates); rotations follow
:mod:`aoc_core.sim.geometry`.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aoc_core.sim import geometry

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes (y up, -z forward) <-> OpenCV


def _import_pyrender():
    """Import pyrender, after torch and Lightning: importing Lightning in a process that already
    holds a Mesa (llvmpipe) GL context crashes it, the other order is fine. A worker of one pool
    call (:mod:`aoc_core.runner.workers`) skips Lightning: its function loads its encoder before rendering."""
    import torch  # noqa: F401
    import torchvision  # noqa: F401

    from aoc_core.runner import workers

    if not workers.runs_one_function():
        import pytorch_lightning  # noqa: F401
    import pyrender

    return pyrender


def choose_gl_platform(preference: str = "auto") -> str:
    """Set ``PYOPENGL_PLATFORM`` before pyrender is imported: EGL, or OSMesa where EGL fails.

    ``auto`` keeps a value the user exported, else tries EGL in a subprocess (a failed EGL
    context can leave this process unusable) and falls back to OSMesa.
    """
    if preference != "auto":
        os.environ["PYOPENGL_PLATFORM"] = preference
        return preference
    if os.environ.get("PYOPENGL_PLATFORM"):
        return os.environ["PYOPENGL_PLATFORM"]
    probe = "import pyrender; pyrender.OffscreenRenderer(8, 8).delete()"
    for platform in ("egl", "osmesa"):
        env = dict(os.environ, PYOPENGL_PLATFORM=platform)
        if subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True).returncode == 0:
            os.environ["PYOPENGL_PLATFORM"] = platform
            return platform
    raise RuntimeError(
        "no headless OpenGL: EGL and OSMesa both failed. Install Mesa's EGL (libegl1) or OSMesa "
        "(apt-get install -y libosmesa6) and set PYOPENGL_PLATFORM=egl or osmesa."
    )


@dataclass(frozen=True)
class RenderSettings:
    size: int = 128  # output crop side in pixels
    crop_scale: float = 1.2  # crop side / longer side of the projected bounding box
    distance_factor: float = 1.5  # camera distance / norm of the bbox extents
    yfov: float = np.pi / 3  # of the virtual full-frame camera
    full_px: int = 640  # side of the virtual full frame
    light_intensity: float = 5.0  # directional light along the optical axis
    ambient: float = 0.35
    background: tuple = (255, 255, 255)


def settings_from(params: dict) -> RenderSettings:
    """RenderSettings from a ``render`` config subtree (extra keys such as grid sizes are ignored)."""
    names = RenderSettings.__dataclass_fields__
    return RenderSettings(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in params.items() if k in names})


def settings_of(render_dir: Path) -> RenderSettings:
    """The RenderSettings a ``render`` stage artifact was made with (its manifest's params)."""
    from aoc_core.data import artifacts

    return settings_from(artifacts.params(render_dir)["render"])


@dataclass
class View:
    rgb: np.ndarray  # (S, S, 3) uint8
    mask: np.ndarray  # (S, S) bool
    diff_fraction: float  # visible object pixels that show the difference mask / visible pixels
    K: np.ndarray  # (3, 3) intrinsics of the crop, OpenCV convention


def load_textured(mesh_path: Path, diff_mask_path: Path | None = None):
    """Vertices, faces, normals, UVs and an RGBA texture (alpha = difference mask) of a mesh file."""
    import trimesh
    from PIL import Image

    mesh = trimesh.load(mesh_path, force="mesh", process=False)
    if getattr(mesh.visual, "uv", None) is not None:
        # split vertices at creases (box edges) so normals there are not averaged into a bevel
        mesh = trimesh.graph.smooth_shade(mesh, angle=np.radians(35.0))
    image = getattr(getattr(mesh.visual, "material", None), "image", None)
    uv = getattr(mesh.visual, "uv", None)
    if image is None or uv is None:
        raise ValueError(f"{mesh_path}: mesh has no UV coordinates or no texture image")
    rgba = np.array(image.convert("RGBA"))
    rgba[..., 3] = 0
    if diff_mask_path is not None:
        dm = np.array(Image.open(diff_mask_path).convert("L")) > 127
        if dm.shape != rgba.shape[:2]:
            raise ValueError(
                f"{diff_mask_path}: difference mask is {dm.shape[1]}x{dm.shape[0]} px, the texture of "
                f"{mesh_path} {rgba.shape[1]}x{rgba.shape[0]}"
            )
        rgba[dm, 3] = 255
    return (
        np.asarray(mesh.vertices, np.float32),
        np.asarray(mesh.faces, np.uint32),
        np.asarray(mesh.vertex_normals, np.float32),
        np.asarray(uv, np.float32),
        rgba,
    )


def camera_pose_gl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """pyrender's camera-to-world pose (OpenGL axes) for object-to-camera ``R, t``, ``(4, 4)``."""
    pose = np.eye(4)
    pose[:3, :3] = R.T
    pose[:3, 3] = -R.T @ t
    return pose @ _GL_TO_CV


_OFFSCREEN: dict[tuple[int, int], object] = {}


def offscreen(width: int, height: int | None = None):
    """This process's ``OffscreenRenderer`` of ``width`` x ``height`` (square if ``height`` is
    None), created once and reused by the crops and the table scenes alike.

    Deleting one EGL renderer terminates the display that the others share, so they are never
    deleted; the process's exit releases them.
    """
    size = (width, width if height is None else height)
    if size not in _OFFSCREEN:
        _OFFSCREEN[size] = _import_pyrender().OffscreenRenderer(*size)
    return _OFFSCREEN[size]


def textured_mesh(pyrender, v, f, uv, rgba, normals=None, roughness: float = 0.9):
    """A ``pyrender.Mesh`` of one textured primitive (RGB or RGBA texture), matte and opaque."""
    tex = pyrender.Texture(source=rgba, source_channels="RGBA" if rgba.shape[2] == 4 else "RGB")
    mat = pyrender.MetallicRoughnessMaterial(
        baseColorTexture=tex, metallicFactor=0.0, roughnessFactor=roughness, alphaMode="OPAQUE"
    )
    return pyrender.Mesh([pyrender.Primitive(positions=v, normals=normals, texcoord_0=uv, indices=f, material=mat)])


class Renderer:
    """Renders one object at a time into square crops; keep one per process and reuse it."""

    def __init__(self, mesh_path: Path, diff_mask_path: Path | None, settings: RenderSettings):
        import trimesh

        pyrender = _import_pyrender()
        self.pyrender, self.s = pyrender, settings
        v, f, n, uv, rgba = load_textured(mesh_path, diff_mask_path)
        self.hull = np.asarray(trimesh.Trimesh(v, f, process=False).convex_hull.vertices, np.float64)
        self.extent_norm = float(np.linalg.norm(v.max(0) - v.min(0)))
        self.distance = settings.distance_factor * self.extent_norm
        bg = np.array([*settings.background, 0], np.float64) / 255.0
        self.scene = pyrender.Scene(bg_color=bg, ambient_light=[settings.ambient] * 3)
        self.scene.add(textured_mesh(pyrender, v, f, uv, rgba, n))
        self.camera = pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=0.01 * self.distance, zfar=10 * self.distance)
        self.cam_node = self.scene.add(self.camera, pose=np.eye(4))
        self.light = pyrender.DirectionalLight(intensity=settings.light_intensity)
        self.light_node = self.scene.add(self.light, pose=np.eye(4))
        f_full = settings.full_px / 2 / np.tan(settings.yfov / 2)
        c_full = settings.full_px / 2 - 0.5
        self.K_full = np.array([[f_full, 0, c_full], [0, f_full, c_full], [0, 0, 1.0]])
        self.renderer = offscreen(settings.size)

    def crop_intrinsics(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Intrinsics of the square crop around the projected hull under pose (R, t), ``(3, 3)``."""
        corner, side = geometry.projected_square(self.K_full, R, t, self.hull, self.s.crop_scale)
        scale = self.s.size / side
        f = self.K_full[0, 0] * scale
        c = (self.K_full[:2, 2] + 0.5 - corner) * scale - 0.5
        return np.array([[f, 0, c[0]], [0, f, c[1]], [0, 0, 1.0]])

    def render(self, R: np.ndarray, light_intensity: float | None = None, light_tilt: np.ndarray | None = None) -> View:
        """The crop of the object seen with object-to-camera rotation ``R (3, 3)``.

        The directional light shines along the optical axis unless ``light_tilt (3, 3)`` turns it
        (a rotation in camera axes); ``light_intensity`` overrides the settings' intensity.
        """
        t = np.array([0.0, 0.0, self.distance])
        K = self.crop_intrinsics(R, t)
        self.camera.fx, self.camera.fy = K[0, 0], K[1, 1]
        self.camera.cx, self.camera.cy = K[0, 2] + 0.5, K[1, 2] + 0.5  # pyrender: pixel-edge coords
        pose = camera_pose_gl(R, t)
        self.scene.set_pose(self.cam_node, pose)
        if light_tilt is not None:
            tilt = np.eye(4)
            tilt[:3, :3] = _GL_TO_CV[:3, :3] @ light_tilt @ _GL_TO_CV[:3, :3]
            self.scene.set_pose(self.light_node, pose @ tilt)
        else:
            self.scene.set_pose(self.light_node, pose)
        self.light.intensity = self.s.light_intensity if light_intensity is None else light_intensity
        color, depth = self.renderer.render(self.scene, flags=self.pyrender.RenderFlags.RGBA)
        mask = depth > 0
        n = int(mask.sum())
        diff = float((mask & (color[..., 3] >= 128)).sum() / n) if n else 0.0
        return View(np.ascontiguousarray(color[..., :3]), mask, diff, K)

    def close(self) -> None:
        """Release the scene; the process's OffscreenRenderer stays for the next object."""
        self.scene.clear()


# ---------------------------------------------------------------------------- batch rendering
_RENDERERS: dict = {}


def cached_renderer(mesh_path, diff_mask_path, settings: RenderSettings) -> Renderer:
    """This process's renderer of one object, made on first use (the scenes share one context)."""
    key = (str(mesh_path), str(diff_mask_path), settings)
    if key not in _RENDERERS:
        _RENDERERS[key] = Renderer(mesh_path, diff_mask_path, settings)
    return _RENDERERS[key]


def random_lights(
    n: int, seed: int, intensity: tuple[float, float], max_tilt_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-view light intensities ``(n,)`` and tilts ``(n, 3, 3)`` drawn from ``seed``: the light
    turned away from the optical axis by up to ``max_tilt_deg`` in a random direction."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    power = rng.uniform(*intensity, size=n)
    phi = rng.uniform(0, 2 * np.pi, size=n)
    tilt = np.radians(max_tilt_deg) * np.sqrt(rng.uniform(0, 1, size=n))
    axes = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], 1) * tilt[:, None]
    return power, Rotation.from_rotvec(axes).as_matrix()


def render_range(
    mesh_path,
    diff_mask_path,
    settings: RenderSettings,
    R: np.ndarray,
    start: int = 0,
    lights: tuple[np.ndarray, np.ndarray] | None = None,
) -> dict:
    """Render the views ``R (M, 3, 3)``, which are views ``start:start + M`` of a larger set.

    ``lights``: optional per-view ``(intensity (M,), tilt (M, 3, 3))`` from :func:`random_lights`.
    """
    r = cached_renderer(mesh_path, diff_mask_path, settings)
    views = [r.render(R[i], *((lights[0][i], lights[1][i]) if lights is not None else ())) for i in range(len(R))]
    return {
        "start": start,
        "rgb": np.stack([v.rgb for v in views]),
        "mask": np.stack([v.mask for v in views]),
        "diff_fraction": np.array([v.diff_fraction for v in views], np.float32),
        "K": np.stack([v.K for v in views]),
        "distance": r.distance,
        "K_full": r.K_full,
    }


def _render_range_args(args):
    return render_range(*args)


def render_views(
    mesh_path,
    diff_mask_path,
    settings: RenderSettings,
    R: np.ndarray,
    workers: int = 1,
    chunk: int = 64,
    lights: tuple[np.ndarray, np.ndarray] | None = None,
):
    """Yield the chunks of :func:`render_range` over all of ``R`` in index order.

    The work is split into fixed index ranges of ``chunk`` views whatever the number of workers,
    and each view depends only on its own pose, so the arrays are identical for any ``workers``.
    """
    ranges = [(s, min(s + chunk, len(R))) for s in range(0, len(R), chunk)]
    jobs = [
        (mesh_path, diff_mask_path, settings, R[s:e], s, None if lights is None else (lights[0][s:e], lights[1][s:e]))
        for s, e in ranges
    ]
    from aoc_core.runner import workers as pool

    yield from pool.imap(_render_range_args, jobs, workers)
