"""Stage ``record``: simulated robot-camera recordings of every object, in the BOP format.

For each object and each of ``record.placements`` yaw placements on a textured table, a scene is
recorded along each trajectory of ``record.trajectories`` (parallel circles of constant elevation
looking at the object): full frames with RealSense-like intrinsics, varied room light, sensor
noise, optional distractors, and the *uncleaned* source mesh (a small sim-to-real gap), rasterised
by pyrender (``record.renderer=pyrender``, the engine of the training views) or path-traced by
Mitsuba (``mitsuba``: :mod:`aoc_core.pathtrace`, soft shadows, highlights, a room light: a domain
gap the training never sees). Writes a
BOP dataset under ``bop/``: ``camera.json``, ``models/`` (PLY in mm, ``models_info.json``), one
split per trajectory (``test_<trajectory>/<scene_id>/`` with ``scene_camera.json``,
``scene_gt.json``, ``scene_gt_info.json``, ``rgb/``, ``depth/``, ``mask/``, ``mask_visib/``), and
``scenes.json`` (object, placement and camera circle of every image); ``frames.png`` shows a few,
and with the path tracer ``renderers.png`` shows the same poses rasterised and path-traced.
A user's own recordings in the same format can replace it (``validate.bop_split``).
"""

import json

import numpy as np
from tqdm import tqdm

from aoc_core import artifacts, bop, pathtrace, render, report, scene, shards, store

NAME = "record"
VERSION = 1
PARAMS = ["record", "seed"]
OUTPUTS = [
    "bop/camera.json",
    "bop/scenes.json",
    "bop/models/models_info.json",
    "frames.png",
]  # what the runner checks before it publishes


def record_scene(job: dict) -> dict:
    """Render one scene folder (one object, one placement, one trajectory); return its index rows."""

    render.choose_gl_platform(job["gl_platform"])
    c = job["cfg"]
    cam = job["camera"]
    model = scene.source_model(job["objects_dir"], job["cleanup_dir"], job["name"], c["mesh"])
    rng = np.random.default_rng(job["seed"])
    offset = rng.uniform(-c["offset_m"], c["offset_m"], 2)
    tab = scene.TableScene(
        model,
        cam,
        np.radians(job["yaw_deg"]),
        offset,
        job["seed"],
        light_intensity=c["light_intensity"],
        ambient=c["ambient"],
        distractors=c["distractors"],
        table_texture=c["table_texture"],
    )
    camera = tab  # what takes the pictures: the rasteriser, or the path tracer of the same scene
    if c["renderer"] == "mitsuba":
        m = c["mitsuba"]
        camera = pathtrace.PathTracedScene(
            tab,
            np.random.default_rng([*job["seed"], 1]),
            spp=m["spp"],
            max_depth=m["max_depth"],
            variant=m["variant"],
            threads=job["threads"],
        )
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
        shot = camera.capture(
            R_w2c[i],
            t_w2c[i],
            np.random.default_rng([job["seed"], i]),
            c["noise_std"],
            c["blur_sigma"],
            c["depth_noise"],
        )
        bop.write_frame(folder, i, shot["rgb"], shot["depth"], {k: [shot[k]] for k in ("mask", "mask_visib")})
        if i in job["pairs"] and "rgb_raster" in shot:  # both renderers' pictures of this pose, for renderers.png
            pairs.append([_thumb(shot["rgb_raster"]), _thumb(shot["rgb"])])
        R_m2c, t_m2c = tab.object_pose_in_camera(R_w2c[i], t_w2c[i])
        cams[i] = bop.camera_entry(cam.K, R_w2c[i], t_w2c[i])
        gts[i] = [bop.gt_entry(job["obj_id"], R_m2c, t_m2c)]
        infos[i] = [_gt_info(shot["mask"], shot["mask_visib"])]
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


def _thumb(rgb: np.ndarray) -> np.ndarray:
    """A 160 px square tile of a frame (letterboxed)."""
    from PIL import Image

    w = 160
    h = round(rgb.shape[0] * w / rgb.shape[1])
    small = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))
    top = (w - h) // 2
    return np.pad(small, ((top, w - h - top), (0, 0), (0, 0)))


def _pair_frames(trajectory: dict) -> list[int]:
    """Which frames of a scene renderers.png shows: three azimuths of the middle circle."""
    n, k = trajectory["azimuths"], len(trajectory["elevations_deg"]) // 2
    return [k * n + i * n // 3 for i in range(3)]


def _gt_info(mask, visib) -> dict:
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


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    from omegaconf import OmegaConf

    c = OmegaConf.to_container(ctx.cfg.record, resolve=True)
    if c["renderer"] == "mitsuba":
        pathtrace.import_mitsuba(c["mitsuba"]["variant"])  # a missing package is an error before any frame
    listing = artifacts.objects(ctx.inputs["cleanup"])
    names = [o["name"] for o in listing]
    cam = scene.camera_from(ctx.cfg.record.camera)
    root = ctx.out / "bop"
    write_models(ctx.inputs["cleanup"], names, root / "models")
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
    jobs = []
    first = next(iter(c["trajectories"]))
    for trajectory in c["trajectories"]:
        scene_id = 0
        for k, name in enumerate(names):
            for p in range(c["placements"]):
                scene_id += 1
                yaw = 360.0 * p / c["placements"] + float(np.random.default_rng([ctx.cfg.seed, k, p]).uniform(-10, 10))
                jobs.append(
                    {
                        "name": name,
                        "obj_id": k + 1,
                        "yaw_deg": yaw,
                        "placement": p,
                        "trajectory": trajectory,
                        "scene_id": scene_id,
                        "seed": [int(ctx.cfg.seed), k, p, len(jobs)],
                        "cfg": c,
                        "camera": cam,
                        "folder": bop.scene_folder(root, f"test_{trajectory}", scene_id),
                        "gl_platform": ctx.gl_platform,
                        "threads": 1 if ctx.workers > 1 else None,
                        "pairs": _pair_frames(c["trajectories"][trajectory]) if trajectory == first and p == 0 else [],
                        "objects_dir": ctx.inputs["objects"],
                        "cleanup_dir": ctx.inputs["cleanup"],
                    }
                )
    n_frames = (
        sum(len(t["elevations_deg"]) * t["azimuths"] for t in c["trajectories"].values()) * c["placements"] * len(names)
    )
    bar = tqdm(total=n_frames, desc="record", unit="frame", disable=not ctx.progress)
    index, visib, pairs = {t: {} for t in c["trajectories"]}, [], {}
    for job, res in zip(jobs, shards.map_units(record_scene, jobs, ctx.workers)):
        if res["pairs"]:
            pairs[job["name"]] = [tile for pair in res["pairs"] for tile in pair]
        index[job["trajectory"]][job["scene_id"]] = {
            "object": job["name"],
            "obj_id": job["obj_id"],
            "placement": job["placement"],
            "yaw_deg": job["yaw_deg"],
            "images": res["rows"],
        }
        visib += res["visib_fract"]
        bar.update(len(res["rows"]))
    bar.close()
    store.write_json(root / artifacts.SCENES, index)
    artifacts.write_objects(root, [{"obj_id": k + 1, "name": n} for k, n in enumerate(names)])
    _sheet(root, c, names, ctx.out / "frames.png")
    if pairs:  # the same poses rasterised and path-traced, side by side
        report.contact_sheet(
            list(pairs.values()),
            list(pairs),
            [["raster", "path-traced"] * (len(t) // 2) for t in pairs.values()],
            scale_to=160,
        ).save(ctx.out / "renderers.png")
    return {
        "frames": n_frames,
        "scenes": len(jobs),
        "renderer": c["renderer"],
        "splits": [f"test_{t}" for t in c["trajectories"]],
        "mean_visib_fract": float(np.mean(visib)),
        "min_visib_fract": float(np.min(visib)),
    }


def _sheet(root, c, names, path) -> None:
    """A few frames of the first trajectory per object, downscaled: what the robot camera saw."""
    from PIL import Image

    first = next(iter(c["trajectories"]))
    rows, labels = [], []
    for k, name in enumerate(names):
        sc = bop.BopScene(bop.scene_folder(root, f"test_{first}", k * c["placements"] + 1))
        picks = np.linspace(0, len(sc.im_ids) - 1, 6).astype(int)
        frames = [np.asarray(Image.open(sc.image_path(sc.im_ids[i])).convert("RGB").resize((160, 120))) for i in picks]
        rows.append([np.pad(f, ((20, 20), (0, 0), (0, 0))) for f in frames])  # letterboxed to square tiles
        labels.append(name)
    report.contact_sheet(rows, labels, scale_to=160).save(path)
