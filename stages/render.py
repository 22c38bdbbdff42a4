"""Stage ``render``: clean views of every object on the Fibonacci x in-plane grid.

Writes ``<object>/views.zarr`` (rgb, mask, R, direction/in-plane indices, diff_fraction, K) and
``sheet.png``, a contact sheet with the objects in rows and the same poses in columns.
"""

import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from tqdm import tqdm

from aoc_core import geometry, render, report, store

NAME = "render"
VERSION = 1
PARAMS = ["render"]
CODE = ["aoc_core.render", "aoc_core.geometry", "aoc_core.report", "aoc_core.store"]


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    src = ctx.inputs["cleanup"]
    listing = json.loads((src / "objects.json").read_text())
    s = render.settings_from(ctx.cfg.render)
    R, di, ki = geometry.view_grid(ctx.cfg.render.n_directions, ctx.cfg.render.n_inplane)
    n, S, chunk = len(R), s.size, ctx.cfg.render.chunk
    sample = np.linspace(0, n - 1, min(12, n)).round().astype(int)
    rows, captions, summary = [], [], {}
    for obj in listing:
        name = obj["name"]
        diff_mask = src / name / "diff_mask.png" if obj["diff_mask"] else None
        g = store.open_zarr(ctx.out / name / "views.zarr", mode="w")
        arr = store.create_arrays(g, {"rgb": ((n, S, S, 3), "uint8"), "mask": ((n, S, S), "bool"),
                                      "diff_fraction": ((n,), "float32"), "K": ((n, 3, 3), "float64")}, chunk)
        for key, value in {"R": R, "direction_index": di, "inplane_index": ki}.items():
            g.create_array(key, data=value, chunks=(min(chunk, n), *value.shape[1:]))
        bar = tqdm(total=n, desc=f"render {name}", unit="view", disable=not ctx.progress, leave=False)
        with ThreadPoolExecutor(1) as writer:  # compress and write a chunk while the next one renders
            pending = []
            for part in render.render_views(src / name / "mesh.obj", diff_mask, s, R, ctx.workers, chunk):
                sl = slice(part["start"], part["start"] + len(part["rgb"]))
                pending += [writer.submit(arr[key].__setitem__, sl, part[key]) for key in arr]
                bar.update(len(part["rgb"]))
            for job in pending:
                job.result()
        bar.close()
        g.attrs.update({"object": name, "distance_m": part["distance"], "K_full": part["K_full"].tolist(),
                        "rotation_convention": "object-to-camera, OpenCV axes (BOP cam_R_m2c)",
                        "light_intensity": s.light_intensity, "ambient": s.ambient, "crop_scale": s.crop_scale,
                        "n_directions": ctx.cfg.render.n_directions, "n_inplane": ctx.cfg.render.n_inplane,
                        "has_diff_mask": obj["diff_mask"]})
        rows.append(list(arr["rgb"].get_orthogonal_selection((sample,))))
        df = arr["diff_fraction"][:]
        captions.append([f"d={df[i]:.2f}" for i in sample])
        summary[name] = {"views": n, "mean_diff_fraction": float(df.mean()), "views_showing_difference": int((df > 0).sum())}
    report.contact_sheet(rows, [o["name"] for o in listing], captions).save(ctx.out / "sheet.png")
    store.write_json(ctx.out / "objects.json", listing)
    return summary
