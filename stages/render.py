"""Stage ``render``: clean views of every object on the Fibonacci x in-plane grid.

Writes ``<object>/views.zarr`` (rgb, mask, R, direction/in-plane indices, diff_fraction, K) and
``sheet.png``, a contact sheet with the objects in rows and the same poses in columns. Shardable
(:mod:`aoc_core.runner.shards`): one unit is one chunk of ``render.chunk`` views of one object.
"""

import sys

import numpy as np

from aoc_core.data import artifacts, report, store
from aoc_core.runner import shards
from aoc_core.sim import geometry, render

NAME = "render"
VERSION = 1
PARAMS = ["render"]
OUTPUTS = ["objects.json", "*/views.zarr", "sheet.png"]  # what the runner checks before it publishes


def units(ctx) -> list[dict]:
    src = ctx.inputs["cleanup"]
    s = render.settings_from(ctx.cfg.render)
    R, _, _ = geometry.view_grid(ctx.cfg.render.n_directions, ctx.cfg.render.n_inplane)
    out = []
    for obj in artifacts.objects(src):
        diff_mask = artifacts.diff_mask_file(src, obj["name"]) if obj["diff_mask"] else None
        for start in range(0, len(R), ctx.cfg.render.chunk):
            out.append(
                {
                    "object": obj["name"],
                    "mesh": artifacts.mesh_file(src, obj["name"]),
                    "diff_mask": diff_mask,
                    "settings": s,
                    "R": R[start : start + ctx.cfg.render.chunk],
                    "start": start,
                    "gl_platform": ctx.gl_platform,
                }
            )
    return out


def compute(unit: dict) -> dict:
    render.choose_gl_platform(unit["gl_platform"])
    return {"object": unit["object"]} | render.render_range(
        unit["mesh"], unit["diff_mask"], unit["settings"], unit["R"], unit["start"]
    )


def run(ctx) -> dict:
    return shards.run_all(sys.modules[__name__], ctx, "render", lambda u: len(u["R"]))


def assemble(ctx, results) -> dict:
    """Write every object's views.zarr from the unit results (in order), the sheet and summary."""
    listing = artifacts.objects(ctx.inputs["cleanup"])
    s = render.settings_from(ctx.cfg.render)
    R, di, ki = geometry.view_grid(ctx.cfg.render.n_directions, ctx.cfg.render.n_inplane)
    n, S, chunk = len(R), s.size, ctx.cfg.render.chunk
    arrays, last = {}, {}
    for obj in listing:
        g = artifacts.views(ctx.out, obj["name"], "w")
        arrays[obj["name"]] = (
            g,
            store.create_arrays(
                g,
                {
                    "rgb": ((n, S, S, 3), "uint8"),
                    "mask": ((n, S, S), "bool"),
                    "diff_fraction": ((n,), "float32"),
                    "K": ((n, 3, 3), "float64"),
                },
                chunk,
            ),
        )
        for key, value in {"R": R, "direction_index": di, "inplane_index": ki}.items():
            g.create_array(key, data=value, chunks=(min(chunk, n), *value.shape[1:]))
    for part in results:
        _, arr = arrays[part["object"]]
        sl = slice(part["start"], part["start"] + len(part["rgb"]))
        for key in arr:
            arr[key][sl] = part[key]
        last[part["object"]] = part
    sample = np.linspace(0, n - 1, min(12, n)).round().astype(int)
    rows, captions, summary = [], [], {}
    for obj in listing:
        name = obj["name"]
        g, arr = arrays[name]
        g.attrs.update(
            {
                "object": name,
                "distance_m": last[name]["distance"],
                "K_full": last[name]["K_full"].tolist(),
                "rotation_convention": "object-to-camera, OpenCV axes (BOP cam_R_m2c)",
                "light_intensity": s.light_intensity,
                "ambient": s.ambient,
                "crop_scale": s.crop_scale,
                "n_directions": ctx.cfg.render.n_directions,
                "n_inplane": ctx.cfg.render.n_inplane,
                "has_diff_mask": obj["diff_mask"],
            }
        )
        rows.append(list(arr["rgb"].get_orthogonal_selection((sample,))))
        df = arr["diff_fraction"][:]
        captions.append([f"d={df[i]:.2f}" for i in sample])
        summary[name] = {
            "views": n,
            "mean_diff_fraction": float(df.mean()),
            "views_showing_difference": int((df > 0).sum()),
        }
    report.contact_sheet(rows, [o["name"] for o in listing], captions).save(ctx.out / "sheet.png")
    artifacts.write_objects(ctx.out, listing)
    return summary
