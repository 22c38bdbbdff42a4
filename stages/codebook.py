"""Stage ``codebook``: per object, the encoder's template embeddings of clean views over a dense Fibonacci x in-plane
grid, with their rotations (``<object>/codebook.zarr``), and the orientation error of the codebook
on held-out random rotations (``heldout`` in the manifest summary). Shardable
(:mod:`aoc_core.shards`): one unit is one chunk of ``codebook.chunk`` views of one object.
"""

import json
import sys

import numpy as np
from scipy.spatial.transform import Rotation

from aoc_core import encoders, geometry, render, shards, store
from aoc_core.codebook import Codebook

NAME = "codebook"
VERSION = 1
PARAMS = ["codebook", "seed"]


def _grids(ctx):
    c = ctx.cfg.codebook
    R, di, ki = geometry.view_grid(c.n_directions, c.n_inplane)
    return R, di, ki, Rotation.random(c.n_heldout, random_state=ctx.cfg.seed).as_matrix()


def units(ctx) -> list[dict]:
    """Chunks of the codebook grid, then chunks of the held-out rotations, object by object."""
    c = ctx.cfg.codebook
    listing = json.loads((ctx.inputs["render"] / "objects.json").read_text())
    settings = render.settings_of(ctx.inputs["render"])
    R, _, _, held = _grids(ctx)
    out = []
    for obj in listing:
        for kind, rots in (("grid", R), ("heldout", held)):
            for start in range(0, len(rots), c.chunk):
                out.append({"object": obj["name"], "kind": kind, "start": start, "R": rots[start:start + c.chunk],
                            "mesh": ctx.inputs["cleanup"] / obj["name"] / "mesh.obj", "settings": settings,
                            "encoder": ctx.inputs["encoder"], "gl_platform": ctx.gl_platform})
    return out


def compute(unit: dict) -> dict:
    """Render one chunk of views and encode them: grid views as templates (with their masks), the
    held-out views as queries, as a camera's crops are."""
    render.choose_gl_platform(unit["gl_platform"])
    enc = encoders.cached(unit["encoder"])  # before the first render (import order, see aoc_core.render)
    views = render.render_range(unit["mesh"], None, unit["settings"], unit["R"], unit["start"])
    with encoders.one_thread():  # the same bits for any number of workers or shards
        z = enc.encode(views["rgb"], views["mask"]) if unit["kind"] == "grid" else enc.encode(views["rgb"])
    return {k: unit[k] for k in ("object", "kind", "start")} | {"z": z}


def run(ctx) -> dict:
    return shards.run_all(sys.modules[__name__], ctx, "codebook", lambda u: len(u["R"]))


def assemble(ctx, results) -> dict:
    c = ctx.cfg.codebook
    listing = json.loads((ctx.inputs["render"] / "objects.json").read_text())
    R, di, ki, held = _grids(ctx)
    latent = encoders.cached(ctx.inputs["encoder"]).dim
    groups, heldout_z = {}, {o["name"]: np.zeros((len(held), latent), np.float32) for o in listing}
    for obj in listing:
        g = store.open_zarr(ctx.out / obj["name"] / "codebook.zarr", mode="w")
        emb = g.create_array("embeddings", shape=(len(R), latent), chunks=(c.chunk, latent), dtype="float32")
        for key, value in {"R": R, "direction_index": di, "inplane_index": ki}.items():
            g.create_array(key, data=value, chunks=(min(c.chunk, len(R)), *value.shape[1:]))
        g.attrs.update({"object": obj["name"], "n_directions": c.n_directions, "n_inplane": c.n_inplane})
        groups[obj["name"]] = emb
    for part in results:
        sl = slice(part["start"], part["start"] + len(part["z"]))
        if part["kind"] == "grid":
            groups[part["object"]][sl] = part["z"]
        else:
            heldout_z[part["object"]][sl] = part["z"]
    summary = {}
    for obj in listing:
        book = Codebook(groups[obj["name"]][:], R)
        est, _, _ = book.topk(heldout_z[obj["name"]], k=1)
        err = geometry.rotation_angle_deg(est[:, 0], held)
        summary[obj["name"]] = {"entries": len(R), "heldout_median_error_deg": float(np.median(err)),
                                "heldout_mean_error_deg": float(err.mean()), "heldout_views": len(held)}
    store.write_json(ctx.out / "objects.json", listing)
    return summary
