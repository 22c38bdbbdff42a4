"""Stage ``codebook``: per object, AAE embeddings of clean views over a dense Fibonacci x in-plane
grid, with their rotations (``<object>/codebook.zarr``), and the orientation error of the codebook
on held-out random rotations (``heldout`` in the manifest summary)."""

import json

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from aoc_core import aae, geometry, render, store
from aoc_core.codebook import Codebook

NAME = "codebook"
VERSION = 1
PARAMS = ["codebook", "seed"]
CODE = ["aoc_core.codebook", "aoc_core.aae", "aoc_core.render", "aoc_core.geometry"]


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.codebook
    listing = json.loads((ctx.inputs["render"] / "objects.json").read_text())
    settings = render.settings_from(store.read_manifest(ctx.inputs["render"])["params"]["render"])
    encoder, _ = aae.load_trained(ctx.inputs["train_aae"])
    R, di, ki = geometry.view_grid(c.n_directions, c.n_inplane)
    held = Rotation.random(c.n_heldout, random_state=ctx.cfg.seed).as_matrix()
    summary = {}
    for obj in listing:
        mesh = ctx.inputs["cleanup"] / obj["name"] / "mesh.obj"
        g = store.open_zarr(ctx.out / obj["name"] / "codebook.zarr", mode="w")
        emb = g.create_array("embeddings", shape=(len(R), encoder.fc.out_features), chunks=(c.chunk, encoder.fc.out_features), dtype="float32")
        for key, value in {"R": R, "direction_index": di, "inplane_index": ki}.items():
            g.create_array(key, data=value, chunks=(min(c.chunk, len(R)), *value.shape[1:]))
        bar = tqdm(total=len(R), desc=f"codebook {obj['name']}", unit="view", disable=not ctx.progress, leave=False)
        for part in render.render_views(mesh, None, settings, R, ctx.workers, c.chunk):
            emb[part["start"]:part["start"] + len(part["rgb"])] = aae.encode(encoder, part["rgb"])
            bar.update(len(part["rgb"]))
        bar.close()
        g.attrs.update({"object": obj["name"], "n_directions": c.n_directions, "n_inplane": c.n_inplane})
        book = Codebook(emb[:], R)
        crops = np.concatenate([p["rgb"] for p in render.render_views(mesh, None, settings, held, 1, c.chunk)])
        est, _, _ = book.estimate(crops, encoder, k=1)
        err = geometry.rotation_angle_deg(est[:, 0], held)
        summary[obj["name"]] = {"entries": len(R), "heldout_median_error_deg": float(np.median(err)),
                                "heldout_mean_error_deg": float(err.mean()), "heldout_views": len(held)}
    store.write_json(ctx.out / "objects.json", listing)
    return summary
