"""Stage ``codebook``: per object, AAE embeddings of clean views over a dense Fibonacci x in-plane
grid, with their rotations (``<object>/codebook.zarr``), and the orientation error of the codebook
on held-out random rotations (``heldout`` in the manifest summary). Shardable
(:mod:`aoc_core.shards`): one unit is one chunk of ``codebook.chunk`` views of one object.
"""

import json
import sys

import numpy as np
from scipy.spatial.transform import Rotation

from aoc_core import aae, geometry, render, shards, store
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
    settings = render.settings_from(store.read_manifest(ctx.inputs["render"])["params"]["render"])
    R, _, _, held = _grids(ctx)
    arch = json.loads((ctx.inputs["train_aae"] / "model.json").read_text())
    out = []
    for obj in listing:
        for kind, rots in (("grid", R), ("heldout", held)):
            for start in range(0, len(rots), c.chunk):
                out.append({"object": obj["name"], "kind": kind, "start": start, "R": rots[start:start + c.chunk],
                            "mesh": ctx.inputs["cleanup"] / obj["name"] / "mesh.obj", "settings": settings,
                            "weights": ctx.inputs["train_aae"] / "aae.pt", "arch": arch, "gl_platform": ctx.gl_platform})
    return out


_ENCODERS: dict = {}


def compute(unit: dict) -> dict:
    """Render one chunk of views and encode them."""
    render.choose_gl_platform(unit["gl_platform"])
    key = str(unit["weights"])
    if key not in _ENCODERS:
        a = unit["arch"]
        _ENCODERS[key] = aae.load_encoder(unit["weights"], a["size"], a["filters"], a["latent"])
    rgb = render.render_range(unit["mesh"], None, unit["settings"], unit["R"], unit["start"])["rgb"]
    return {k: unit[k] for k in ("object", "kind", "start")} | {"z": aae.encode(_ENCODERS[key], rgb)}


def run(ctx) -> dict:
    return shards.run_all(sys.modules[__name__], ctx, "codebook", lambda u: len(u["R"]))


def assemble(ctx, results) -> dict:
    c = ctx.cfg.codebook
    listing = json.loads((ctx.inputs["render"] / "objects.json").read_text())
    R, di, ki, held = _grids(ctx)
    latent = json.loads((ctx.inputs["train_aae"] / "model.json").read_text())["latent"]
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
