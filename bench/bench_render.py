"""Render throughput: the render stage with 1 and 2 workers against the raw pyrender loop.

The raw loop renders the same frames (same objects, poses, crop intrinsics, size) with one reused
OffscreenRenderer and nothing else: poses and intrinsics are computed before the clock starts, and
nothing is done with the pixels (no masks, no zarr). The stage figure is
views / wall time of the whole stage from its manifest (mesh loading, zarr writes, contact sheet).
Prints figures; asserts nothing.
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from aoc_core.data import artifacts
from aoc_core.runner.pipeline import run_pipeline
from aoc_core.sim import geometry, render
from bench.common import ROOT, config, record


def raw_loop(mesh: Path, R: np.ndarray, s: render.RenderSettings) -> float:
    r = render.Renderer(mesh, None, s)
    frames = []
    for Ri in R:
        t = np.array([0.0, 0.0, r.distance])
        frames.append((render.camera_pose_gl(Ri, t), r.crop_intrinsics(Ri, t)))
    r.renderer.render(r.scene, flags=r.pyrender.RenderFlags.RGBA)  # warm-up
    t0 = time.perf_counter()
    for pose, K in frames:
        r.camera.fx, r.camera.fy, r.camera.cx, r.camera.cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        r.scene.set_pose(r.cam_node, pose)
        r.scene.set_pose(r.light_node, pose)
        r.renderer.render(r.scene, flags=r.pyrender.RenderFlags.RGBA)
    return len(frames) / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", default="foodboxes")
    ap.add_argument("--preset", default="cpu")
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = config(f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={tmp}", "progress=false")
        n_views = cfg.render.n_directions * cfg.render.n_inplane
        stage = {}
        for label, workers in (("1 cold", 1), ("1", 1), ("2", 2)):  # "cold": pays imports and GL set-up
            out = run_pipeline(
                cfg,
                ROOT / "pipeline.yaml",
                target="render",
                force="render",
                workers=workers,
                progress=False,
                echo=lambda line: None,
            )
            n_objects = len(artifacts.objects(out[1].path))
            stage[label] = n_objects * n_views / out[-1].wall_s
        cleaned = out[1].path
        names = [o["name"] for o in artifacts.objects(cleaned)]
        s = render.RenderSettings(size=cfg.render.size, light_intensity=cfg.render.light_intensity)
        R, _, _ = geometry.view_grid(cfg.render.n_directions, cfg.render.n_inplane)
        raw = float(np.mean([raw_loop(artifacts.mesh_file(cleaned, n), R, s) for n in names]))
    print(f"render benchmark: group {args.group}, preset {args.preset}, {n_views} views/object at {cfg.render.size} px")
    print(f"{'what':<32}{'views/s':>10}{'vs raw':>10}")
    print(f"{'raw pyrender loop':<32}{raw:>10.1f}{1.0:>10.2f}")
    for w, v in stage.items():
        print(f"{f'render stage, {w} worker(s)':<32}{v:>10.1f}{v / raw:>10.2f}")
    print("stage figures: views / stage wall time from the manifest (mesh loading, zarr writes, sheet included)")
    record(
        {
            "render_views_per_s": {str(w): round(v, 1) for w, v in stage.items()},
            "render_raw_views_per_s": round(raw, 1),
            "render_stage_vs_raw": {str(w): round(v / raw, 3) for w, v in stage.items()},
        }
    )


if __name__ == "__main__":
    main()
