"""Stage ``codebook``: per object, the encoder's template embeddings of clean views over a dense Fibonacci x in-plane
grid, with their rotations (``<object>/codebook.zarr``), and the orientation error of the codebook
on held-out random rotations (``heldout.json``), and the temperature that turns the encoder's
similarity into a likelihood of the object, fitted on those views augmented as a camera might see
them (``calibration.json``, :func:`aoc_core.perception.codebook.fit_temperature`). Shardable
(:mod:`aoc_core.runner.shards`): one unit is one chunk of ``codebook.chunk`` views of one object.
"""

import sys

import numpy as np
from scipy.spatial.transform import Rotation

from aoc_core.data import artifacts, store
from aoc_core.perception import encoders
from aoc_core.perception.codebook import Codebook, fit_temperature
from aoc_core.runner import shards
from aoc_core.sim import geometry, render

NAME = "codebook"
VERSION = 1
PARAMS = ["codebook", "aae.augment", "seed"]
OUTPUTS = [
    "objects.json",
    artifacts.HELDOUT,
    artifacts.CALIBRATION,
    "*/codebook.zarr",
]  # what the runner checks before it publishes


def _grids(ctx):
    c = ctx.cfg.codebook
    R, di, ki = geometry.view_grid(c.n_directions, c.n_inplane)
    return R, di, ki, Rotation.random(c.n_heldout, random_state=ctx.cfg.seed).as_matrix()


def units(ctx) -> list[dict]:
    """Chunks of the codebook grid, then chunks of the held-out rotations, object by object."""
    c = ctx.cfg.codebook
    listing = artifacts.objects(ctx.inputs["render"])
    settings = render.settings_of(ctx.inputs["render"])
    R, _, _, held = _grids(ctx)
    out = []
    for obj in listing:
        for kind, rots in (("grid", R), ("heldout", held)):
            for start in range(0, len(rots), c.chunk):
                out.append(
                    {
                        "object": obj["name"],
                        "kind": kind,
                        "start": start,
                        "R": rots[start : start + c.chunk],
                        "mesh": artifacts.mesh_file(ctx.inputs["cleanup"], obj["name"]),
                        "settings": settings,
                        "encoder": ctx.inputs["encoder"],
                        "gl_platform": ctx.gl_platform,
                        "augment": store.plain(ctx.cfg.aae.augment) if kind == "heldout" else None,
                        "seed": [ctx.cfg.seed, listing.index(obj), start],
                    }
                )
    return out


def compute(unit: dict) -> dict:
    """Render one chunk of views and encode them: grid views as templates (with their masks), the
    held-out views as queries, as a camera's crops are."""
    render.choose_gl_platform(unit["gl_platform"])
    enc = encoders.cached(unit["encoder"])  # before the first render (import order, see aoc_core.sim.render)
    views = render.render_range(unit["mesh"], None, unit["settings"], unit["R"], unit["start"])
    out = {k: unit[k] for k in ("object", "kind", "start")}
    with encoders.one_thread():  # the same bits for any number of workers or shards
        if unit["kind"] == "grid":
            return out | {"z": enc.encode(views["rgb"], views["mask"])}
        return out | {
            "z": enc.encode(views["rgb"]),
            "z_aug": enc.encode(augmented(views, unit["augment"], unit["seed"])),
        }


def augmented(views: dict, p: dict, seed) -> np.ndarray:
    """The views as a camera might see them (the AAE's training augmentation: photo backgrounds,
    colour, blur, noise), seeded by ``seed``: the queries the similarity temperature is fitted on."""
    import torch

    from aoc_core.perception import aae
    from aoc_core.sim import backgrounds

    gen = np.random.default_rng(seed)
    torch.manual_seed(int(gen.integers(1 << 31)))
    bank = backgrounds.background_bank("mixed", views["rgb"].shape[1], int(gen.integers(1 << 31)))
    x = torch.from_numpy(views["rgb"]).permute(0, 3, 1, 2).float() / 255.0
    with torch.no_grad():
        y = aae.Augment(bank, p)(x, torch.from_numpy(views["mask"]))
    return (y * 255).round().byte().permute(0, 2, 3, 1).numpy()


def run(ctx) -> dict:
    return shards.run_all(sys.modules[__name__], ctx, "codebook", lambda u: len(u["R"]))


def assemble(ctx, results) -> dict:
    c = ctx.cfg.codebook
    listing = artifacts.objects(ctx.inputs["render"])
    R, di, ki, held = _grids(ctx)
    latent = encoders.cached(ctx.inputs["encoder"]).dim
    groups, heldout_z = {}, {o["name"]: np.zeros((len(held), latent), np.float32) for o in listing}
    aug_z = {o["name"]: np.zeros((len(held), latent), np.float32) for o in listing}
    for obj in listing:
        g = artifacts.codebook(ctx.out, obj["name"], "w")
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
            aug_z[part["object"]][sl] = part["z_aug"]
    summary = {}
    for obj in listing:
        book = Codebook(groups[obj["name"]][:], R)
        est, _, _ = book.topk(heldout_z[obj["name"]], k=1)
        err = geometry.rotation_angle_deg(est[:, 0], held)
        summary[obj["name"]] = {
            "entries": len(R),
            "heldout_median_error_deg": float(np.median(err)),
            "heldout_mean_error_deg": float(err.mean()),
            "heldout_views": len(held),
        }
    books = [Codebook(groups[o["name"]][:], R) for o in listing]
    sims = np.concatenate([np.stack([(aug_z[o["name"]] @ b.embeddings.T).max(1) for b in books], 1) for o in listing])
    truth = np.repeat(np.arange(len(listing)), len(held))
    calib = fit_temperature(sims, truth) if len(held) else {"temperature": None}
    artifacts.write_objects(ctx.out, listing)
    artifacts.write(ctx.out, artifacts.HELDOUT, summary)
    artifacts.write(ctx.out, artifacts.CALIBRATION, calib)
    return summary
