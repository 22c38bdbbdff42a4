"""Path-traced recordings: the same table scenes as :class:`aoc_core.sim.scene.TableScene`, rendered
by Mitsuba 3 on the CPU.

:class:`PathTracedScene` mirrors a built ``TableScene`` node by node (the same meshes, poses,
textures and light direction), so both renderers show the same scene from the same camera. What
differs is what a real camera sees and a rasteriser does not: soft shadows from an area light,
interreflections, glossy highlights (a principled material), a room-like environment light,
auto-exposure with a random offset, path-tracing noise on top of the sensor noise, and the sRGB
response. Depth and the object masks come from the rasteriser of the same scene and camera (exact
geometry, no sampling noise).

Variant: ``llvm_ad_rgb`` (the fast one) needs LLVM >= 19 (``apt-get install libllvm19``); with an
older LLVM it aborts the process, so it is chosen only when ``libLLVM-19`` (or newer) is found, and
``scalar_rgb`` (about 5x slower, no LLVM) otherwise.
"""

from __future__ import annotations

import glob
import os
import re

import numpy as np

from aoc_core.sim import scene

_LLVM_GLOBS = ("/usr/lib/*/libLLVM*.so*", "/usr/lib/llvm-*/lib/libLLVM*.so*")


def _llvm_library() -> str | None:
    """A libLLVM of version 19 or newer (``DRJIT_LIBLLVM_PATH`` if set), or None."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    found = {}
    for path in (p for pattern in _LLVM_GLOBS for p in glob.glob(pattern)):
        m = re.search(r"(?:libLLVM-|libLLVM\.so\.|llvm-)(\d+)", path)
        if m and int(m.group(1)) >= 19:
            found.setdefault(int(m.group(1)), path)
    return found[max(found)] if found else None


def import_mitsuba(variant: str = "auto", threads: int | None = None):
    """Mitsuba with ``variant`` set (``auto``: ``llvm_ad_rgb`` when a usable LLVM is installed,
    else ``scalar_rgb``); a clear error when the package is absent."""
    if variant == "auto":
        lib = _llvm_library()
        if lib:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
        variant = "llvm_ad_rgb" if lib else "scalar_rgb"
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        raise RuntimeError(
            "record.renderer=mitsuba needs the mitsuba package: `make setup` installs it "
            "(.venv/bin/pip install 'mitsuba==3.9.0')"
        ) from e
    if mi.variant() != variant:
        mi.set_variant(variant)
    if threads is not None:
        dr.set_thread_count(threads)
    return mi


def _linear(rgb_u8: np.ndarray) -> np.ndarray:
    """sRGB uint8 texture -> linear float32 RGB."""
    x = rgb_u8[..., :3].astype(np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def room_environment(rng: np.random.Generator, ambient: float, height: int = 32) -> np.ndarray:
    """An equirectangular ``(H, 2H, 3)`` radiance map of a room: a bright ceiling, darker walls and
    floor, a colour temperature and one window, scaled so the upper hemisphere averages ``ambient``."""
    elev = np.linspace(np.pi / 2, -np.pi / 2, height)[:, None]  # row 0 = straight up
    az = np.linspace(-np.pi, np.pi, 2 * height, endpoint=False)[None]
    up = np.clip(np.sin(elev), 0, 1)
    base = 0.35 + 0.65 * up * np.ones_like(az)
    base = np.where(elev < 0, 0.3 + 0.1 * rng.random(), base)  # the floor
    w_az, w_el = rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 0.6)
    window = np.exp(-((np.angle(np.exp(1j * (az - w_az))) / 0.35) ** 2 + ((elev - w_el) / 0.25) ** 2))
    img = (base + rng.uniform(1.0, 3.0) * window)[..., None] * rng.uniform(0.85, 1.15, 3)
    return (img * ambient / img[: height // 2].mean()).astype(np.float32)


class PathTracedScene:
    """Mitsuba's copy of one :class:`~aoc_core.sim.scene.TableScene`; :meth:`capture` returns the same
    dictionary as ``TableScene.capture``."""

    def __init__(
        self,
        table: scene.TableScene,
        rng: np.random.Generator,
        spp: int = 16,
        max_depth: int = 4,
        variant: str = "auto",
        threads: int | None = None,
        roughness=(0.25, 0.6),
        light_size_m: float = 0.5,
        light_distance_m: float = 2.0,
        exposure_ev=(-0.5, 0.5),
    ):
        self.mi = mi = import_mitsuba(variant, threads)
        self.table, self.spp, self.exposure_ev = table, spp, exposure_ev
        pr = table.scene
        self.shapes = shapes = {}
        for k, node in enumerate(pr.mesh_nodes):
            shapes[f"shape{k}"] = self._mesh(
                f"shape{k}", node.mesh.primitives[0], pr.get_pose(node), float(rng.uniform(*roughness))
            )
        self.object_key = f"shape{list(pr.mesh_nodes).index(table.object_node)}"
        (light,) = pr.directional_light_nodes
        travel = -pr.get_pose(light)[:3, 2]  # pyrender lights shine along their -Z
        eye = table.center - light_distance_m * travel
        area = light_size_m**2
        radiance = float(light.light.intensity) * light_distance_m**2 / area  # irradiance at the object ~ intensity
        self.scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "path", "max_depth": max_depth},
                "sensor": self._sensor(np.eye(3), np.zeros(3)),
                "room": {
                    "type": "envmap",
                    "bitmap": mi.Bitmap(room_environment(rng, float(pr.ambient_light[0]))),
                    "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], 90),
                },  # the map's up (+Y) to +Z
                "lamp": {
                    "type": "rectangle",
                    "emitter": {"type": "area", "radiance": {"type": "rgb", "value": radiance}},
                    "to_world": mi.ScalarTransform4f().look_at(
                        origin=eye.tolist(), target=table.center.tolist(), up=[0, 0, 1]
                    )
                    @ mi.ScalarTransform4f().scale([light_size_m / 2, light_size_m / 2, 1.0]),
                },
                **shapes,
            }
        )
        self.params = mi.traverse(self.scene)

    def _mesh(self, name: str, prim, pose: np.ndarray, roughness: float):
        mi = self.mi
        tex = prim.material.baseColorTexture.source
        props = mi.Properties()
        props["bsdf"] = mi.load_dict(
            {
                "type": "principled",
                "roughness": roughness,
                "specular": 0.5,
                "base_color": {"type": "bitmap", "bitmap": mi.Bitmap(_linear(np.asarray(tex))), "raw": True},
            }
        )
        v = (np.asarray(prim.positions, np.float64) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
        n = None if prim.normals is None else (np.asarray(prim.normals, np.float64) @ pose[:3, :3].T).astype(np.float32)
        uv = np.asarray(prim.texcoord_0, np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF texture rows from the top, Mitsuba's v from the bottom
        m = mi.Mesh(
            name, len(v), len(prim.indices), has_vertex_normals=n is not None, has_vertex_texcoords=True, props=props
        )
        p = mi.traverse(m)
        p["vertex_positions"] = v.ravel()
        p["faces"] = np.asarray(prim.indices, np.uint32).ravel()
        p["vertex_texcoords"] = uv.ravel()
        if n is not None:
            p["vertex_normals"] = n.ravel()
        p.update()
        return m

    def _to_world(self, R_w2c: np.ndarray, t_w2c: np.ndarray):
        """Mitsuba's camera looks along +Z with +X to the image's left and +Y up: OpenCV's with X, Y flipped."""
        c2w = np.eye(4)
        c2w[:3, :3] = R_w2c.T @ np.diag([-1.0, -1.0, 1.0])
        c2w[:3, 3] = -R_w2c.T @ t_w2c
        return self.mi.ScalarTransform4f(c2w.tolist())

    def _sensor(self, R_w2c, t_w2c) -> dict:
        c = self.table.camera_model
        if abs(c.fx - c.fy) > 1e-6 * c.fx:  # Mitsuba's pinhole has square pixels: one focal length
            raise ValueError(
                f"record.renderer=mitsuba needs square pixels (record.camera.fx == fy), got fx={c.fx}, fy={c.fy}"
            )
        return {
            "type": "perspective",
            "fov_axis": "x",
            "fov": float(np.degrees(2 * np.arctan(c.width / (2 * c.fx)))),
            "principal_point_offset_x": -(c.cx + 0.5 - c.width / 2) / c.width,
            "principal_point_offset_y": -(c.cy + 0.5 - c.height / 2) / c.height,
            "near_clip": 0.02,
            "far_clip": 10.0,
            "to_world": self._to_world(R_w2c, t_w2c),
            # a box filter: each sample lands in its own pixel only (see radiance() on why)
            "film": {"type": "hdrfilm", "width": c.width, "height": c.height, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": self.spp},
        }

    def radiance(
        self, R_w2c: np.ndarray, t_w2c: np.ndarray, seed: int, spp: int | None = None, integrator=None
    ) -> np.ndarray:
        """The path-traced linear RGB ``(H, W, 3) float32`` of a world-to-camera pose, the same for
        any number of render threads.

        Threads add their samples into the film in whatever order they finish, and float sums
        depend on order. With a box filter each sample lands in one pixel, and with a power-of-two
        count per pixel a pixel's samples never straddle two threads' work blocks, so each pixel
        is summed by one thread in a fixed order. Any other count is rendered as power-of-two passes
        (12 = 8 + 4) averaged here in a fixed order."""
        self.params["sensor.to_world"] = self._to_world(R_w2c, t_w2c)
        self.params.update()
        spp = spp or self.spp
        passes = [1 << b for b in reversed(range(spp.bit_length())) if spp >> b & 1]
        total = None
        for k, n in enumerate(passes):
            img = (
                np.asarray(
                    self.mi.render(self.scene, self.params, seed=(seed + k) & 0xFFFFFFFF, spp=n, integrator=integrator),
                    np.float64,
                )[..., :3]
                * n
            )
            total = img if total is None else total + img
        return (total / spp).astype(np.float32)

    def object_mask(self, R_w2c: np.ndarray, t_w2c: np.ndarray) -> np.ndarray:
        """``(H, W) bool``: where the path tracer's camera sees the object (the object alone, one
        sample at each pixel's centre)."""
        sensor = self._sensor(R_w2c, t_w2c)
        sensor["film"]["rfilter"] = {"type": "box"}
        sensor["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
        alone = self.mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "aov", "aovs": "z:depth"},
                "sensor": sensor,
                "object": self.shapes[self.object_key],
            }
        )
        return np.asarray(self.mi.render(alone, spp=1))[..., 0] > 0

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
        """One frame as :meth:`TableScene.capture`, its colour path-traced, auto-exposed with a
        random offset, then the same sensor noise; ``rgb_raster``: the rasterised colour."""
        shot = self.table.capture(R_w2c, t_w2c, rng, noise_std, blur_sigma, depth_noise, masks, depth)
        shot["rgb_raster"] = shot["rgb"]  # the rasteriser's picture of the same pose, for comparison
        lin = self.radiance(R_w2c, t_w2c, int(rng.integers(1 << 31)))
        lum = lin @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        key = np.exp(np.mean(np.log(lum + 1e-4)))  # the frame's geometric mean luminance
        gain = 0.18 / key * 2.0 ** rng.uniform(*self.exposure_ev)
        shot["rgb"] = scene.sensor_noise((_srgb(lin * gain) * 255.0).astype(np.float32), rng, noise_std, blur_sigma)
        return shot

    def close(self) -> None:
        self.table.close()
