"""The recording scene, one home for the ``record`` stage and the active stage's online trials:
one object on a textured table, lit and pictured as the ``record`` config says, by the
rasteriser or the path tracer of the same scene; and one scene recorded in the BOP format."""

import numpy as np

from aoc_core.data import artifacts, bop
from aoc_core.sim import pathtrace, render, scene

# the record config's keys that decide what one picture of a scene looks like (the active stage's
# online trials picture their scenes by them too, so they are in its cache key)
PICTURE_KEYS = (
    "camera",
    "noise_std",
    "blur_sigma",
    "light_intensity",
    "ambient",
    "table_texture",
    "mesh",
    "distractors",
    "offset_m",
    "renderer",
    "mitsuba",
)


def table_scene(model, camera: scene.CameraModel, yaw_rad: float, offset_xy, seed, rec) -> scene.TableScene:
    """The table scene of the ``record`` config ``rec`` (a mapping) with ``model`` on it."""
    return scene.TableScene(
        model,
        camera,
        yaw_rad,
        offset_xy,
        seed,
        light_intensity=tuple(rec["light_intensity"]),
        ambient=tuple(rec["ambient"]),
        distractors=rec["distractors"],
        table_texture=rec["table_texture"],
    )


def recording_camera(table: scene.TableScene, rec, rng: np.random.Generator, threads: int | None = None):
    """What takes the pictures: the rasteriser itself, or with ``renderer=mitsuba`` the path tracer
    of the same scene (both have ``capture`` and ``close``)."""
    if rec["renderer"] != "mitsuba":
        return table
    m = rec["mitsuba"]
    return pathtrace.PathTracedScene(
        table, rng, spp=m["spp"], max_depth=m["max_depth"], variant=m["variant"], threads=threads
    )


def record_scene(job: dict) -> dict:
    """Render one scene folder (one object, one placement, one trajectory) into the BOP format;
    return its index rows, the visible fractions and the raster/path-traced pairs to show."""
    render.choose_gl_platform(job["gl_platform"])
    c = job["cfg"]
    cam = job["camera"]
    model = scene.source_model(job["objects_dir"], job["cleanup_dir"], job["name"], c["mesh"])
    rng = np.random.default_rng(job["seed"])
    offset = rng.uniform(-c["offset_m"], c["offset_m"], 2)
    tab = table_scene(model, cam, np.radians(job["yaw_deg"]), offset, job["seed"], c)
    camera = recording_camera(tab, c, np.random.default_rng([*job["seed"], 1]), threads=job["threads"])
    traj = c["trajectories"][job["trajectory"]]
    R_w2c, t_w2c, els, azs = scene.circle_poses(
        tab.center,
        traj["radius_m"],
        traj["elevations_deg"],
        traj["azimuths"],
        azimuth0_deg=float(rng.uniform(0, 360.0 / traj["azimuths"])),
    )
    folder = job["folder"]
    cams, gts, infos, rows, pairs = {}, {}, {}, [], []
    for i in range(len(R_w2c)):
        noise = c["noise_std"], c["blur_sigma"], c["depth_noise"]
        shot = camera.capture(R_w2c[i], t_w2c[i], np.random.default_rng([job["seed"], i]), *noise)
        bop.write_frame(folder, i, shot["rgb"], shot["depth"], {k: [shot[k]] for k in ("mask", "mask_visib")})
        if i in job["pairs"] and "rgb_raster" in shot:  # both renderers' pictures of this pose, for renderers.png
            pairs.append([thumbnail(shot["rgb_raster"]), thumbnail(shot["rgb"])])
        R_m2c, t_m2c = tab.object_pose_in_camera(R_w2c[i], t_w2c[i])
        cams[i] = bop.camera_entry(cam.K, R_w2c[i], t_w2c[i])
        gts[i] = [bop.gt_entry(job["obj_id"], R_m2c, t_m2c)]
        infos[i] = [bop.gt_info(shot["mask"], shot["mask_visib"])]
        rows.append(
            {"scene_id": job["scene_id"], "im_id": i, "elevation_deg": float(els[i]), "azimuth_deg": float(azs[i])}
        )
    camera.close()
    bop.write_json(folder / "scene_camera.json", cams)
    bop.write_json(folder / "scene_gt.json", gts)
    bop.write_json(folder / "scene_gt_info.json", infos)
    return {
        "scene_id": job["scene_id"],
        "rows": rows,
        "visib_fract": [x[0]["visib_fract"] for x in infos.values()],
        "pairs": pairs,
    }


def thumbnail(rgb: np.ndarray, w: int = 160) -> np.ndarray:
    """A ``w`` px square tile of a frame (letterboxed)."""
    from PIL import Image

    h = round(rgb.shape[0] * w / rgb.shape[1])
    small = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))
    top = (w - h) // 2
    return np.pad(small, ((top, w - h - top), (0, 0), (0, 0)))


def write_models(cleanup_dir, names, folder) -> None:
    """``models/obj_<id>.ply`` (mm) and ``models_info.json`` from the cleaned meshes."""
    import trimesh

    folder.mkdir(parents=True)
    info = {}
    for k, name in enumerate(names, start=1):
        m = trimesh.load(artifacts.mesh_file(cleanup_dir, name), force="mesh", process=False)
        m = trimesh.Trimesh(np.asarray(m.vertices) * 1000.0, m.faces, process=False)
        m.export(folder / bop.model_name(k))
        hull = m.convex_hull.vertices
        lo, hi = m.vertices.min(0), m.vertices.max(0)
        d = np.sqrt(((hull[:, None] - hull[None]) ** 2).sum(-1)).max()
        info[k] = {
            "diameter": float(d),
            "min_x": lo[0],
            "min_y": lo[1],
            "min_z": lo[2],
            "size_x": hi[0] - lo[0],
            "size_y": hi[1] - lo[1],
            "size_z": hi[2] - lo[2],
        }
    bop.write_json(folder / "models_info.json", {k: {a: float(b) for a, b in v.items()} for k, v in info.items()})
