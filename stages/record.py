"""Stage ``record``: simulated robot-camera recordings of every object, in the BOP format.

For each object and each of ``record.placements`` yaw placements on a textured table, a scene is
recorded along each trajectory of ``record.trajectories`` (parallel circles of constant elevation
looking at the object): full frames with RealSense-like intrinsics, varied room light, sensor
noise, optional distractors, and the *uncleaned* source mesh (a small sim-to-real gap), rasterised
by pyrender (``record.renderer=pyrender``, the engine of the training views) or path-traced by
Mitsuba (``mitsuba``: :mod:`aoc_core.sim.pathtrace`, soft shadows, highlights, a room light: a domain
gap the training never sees). Writes a
BOP dataset under ``bop/``: ``camera.json``, ``models/`` (PLY in mm, ``models_info.json``), one
split per trajectory (``test_<trajectory>/<scene_id>/`` with ``scene_camera.json``,
``scene_gt.json``, ``scene_gt_info.json``, ``rgb/``, ``depth/``, ``mask/``, ``mask_visib/``), and
``scenes.json`` (object, placement and camera circle of every image); ``frames.png`` shows a few,
and with the path tracer ``renderers.png`` shows the same poses rasterised and path-traced.
A user's own recordings in the same format can replace it (``validate.bop_split``).
"""

import numpy as np
from tqdm import tqdm

from aoc_core.data import artifacts, bop, report, store
from aoc_core.runner import shards
from aoc_core.sim import pathtrace, recording, render, scene

NAME = "record"
VERSION = 1
PARAMS = ["record", "seed"]
OUTPUTS = [
    "bop/camera.json",
    "bop/scenes.json",
    "bop/models/models_info.json",
    "frames.png",
]  # what the runner checks before it publishes
OPTIONAL = ["bop/models/*.ply", "bop/objects.json", "bop/test_*", "renderers.png"]  # frames; both renderers' pairs


def _pair_frames(trajectory: dict) -> list[int]:
    """Which frames of a scene renderers.png shows: three azimuths of the middle circle."""
    n, k = trajectory["azimuths"], len(trajectory["elevations_deg"]) // 2
    return [k * n + i * n // 3 for i in range(3)]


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
    recording.write_models(ctx.inputs["cleanup"], names, root / "models")
    bop.write_camera(root, cam)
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
    for job, res in zip(jobs, shards.map_units(recording.record_scene, jobs, ctx.workers)):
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
