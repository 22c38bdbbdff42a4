"""Stage ``rank``: the ambiguity of every label view of every object (paper, Eq. 3).

For each object A and each view on a sparse Fibonacci grid (no in-plane steps): the best
similarity any other object B reaches, by descent search from B's codebook matches. Writes
``<object>/rank.zarr`` (rgb, R, direction, diff_fraction, raw_similarity, matched_R,
matched_object, renders, history, ambiguity), ``metrics.json`` (agreement with the difference
masks, codebook orientation error), ``pairs_<object>.png`` and ``ambiguity.png``. Shardable
(:mod:`aoc_core.runner.shards`): one unit is ``rank.chunk`` label views of one object searched in another.
"""

import sys

import numpy as np

from aoc_core.data import artifacts, report, store
from aoc_core.perception import ambiguity, encoders
from aoc_core.runner import shards
from aoc_core.sim import geometry, render

NAME = "rank"
VERSION = 1
PARAMS = ["rank"]
OUTPUTS = ["metrics.json", "*/rank.zarr", "pairs_*.png", "ambiguity.png"]  # what the runner checks before it publishes


def _queries(encoder, rgb):
    with encoders.one_thread():  # the same bits in every process (shards run _setup on their own)
        return encoder.encode(rgb)


def _setup(ctx):
    """Names, settings, label rotations and directions, meshes, and the label views of every
    object (rgb, diff_fraction for the ground truth, AAE embedding)."""
    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.rank
    listing = artifacts.objects(ctx.inputs["render"])
    names = [o["name"] for o in listing]
    settings = render.settings_of(ctx.inputs["render"])
    encoder = encoders.cached(ctx.inputs["encoder"])
    directions = geometry.fibonacci_directions(c.n_directions)
    R = geometry.look_at_rotation(directions)
    mesh = {n: artifacts.mesh_file(ctx.inputs["cleanup"], n) for n in names}
    label = {}
    for o in listing:
        dm = artifacts.diff_mask_file(ctx.inputs["cleanup"], o["name"]) if o["diff_mask"] else None
        part = render.render_range(mesh[o["name"]], dm, settings, R)
        label[o["name"]] = {
            "rgb": part["rgb"],
            "diff_fraction": part["diff_fraction"],
            "z": _queries(encoder, part["rgb"]),
        }
    return names, settings, directions, R, mesh, label


def units(ctx) -> list[dict]:
    """One unit: ``rank.chunk`` label views of object A searched in object B."""
    c = ctx.cfg.rank
    names, settings, _, R, mesh, label = _setup(ctx)
    return [
        {
            "mesh": mesh[b],
            "settings": settings,
            "encoder": ctx.inputs["encoder"],
            "codebook": artifacts.codebook_path(ctx.inputs["codebook"], b),
            "schedule": ambiguity.schedule_from(c),
            "z": label[a]["z"][s : s + c.chunk],
            "R": R[s : s + c.chunk],
            "start": s,
            "pair": (a, b),
            "gl_platform": ctx.gl_platform,
        }
        for a in names
        for b in names
        if b != a
        for s in range(0, len(R), c.chunk)
    ]


def compute(unit: dict) -> dict:
    render.choose_gl_platform(unit["gl_platform"])
    return {"pair": unit["pair"]} | ambiguity.search_range(unit)


def run(ctx) -> dict:
    def search(jobs, workers):  # one pool for every pair; one torch thread per job (bit-identical splits)
        return ({"pair": job["pair"]} | part for job, part in zip(jobs, ambiguity.search_all(jobs, workers)))

    return shards.run_all(sys.modules[__name__], ctx, "rank", lambda u: len(u["z"]), search)


def assemble(ctx, results) -> dict:
    c = ctx.cfg.rank
    names, settings, directions, R, mesh, label = _setup(ctx)
    results = ambiguity.max_over_others(names, results, c.normalize, directions, c.smooth_k)
    return write_outputs(ctx, names, R, directions, label, results, mesh, settings, c)


def write_outputs(ctx, names, R, directions, label, results, mesh, settings, c) -> dict:
    heldout = artifacts.heldout(ctx.inputs["codebook"])
    metrics = {}
    for a in names:
        res = results[a]
        g = artifacts.rank(ctx.out, a, "w")
        arrays = {
            "rgb": label[a]["rgb"],
            "R": R,
            "direction": directions,
            "diff_fraction": label[a]["diff_fraction"],
            **res,
        }
        for key, value in arrays.items():
            g.create_array(key, data=np.asarray(value), chunks=(min(256, len(R)), *np.shape(value)[1:]))
        g.attrs.update({"normalize": c.normalize, "smooth_k": c.smooth_k, "objects": names})
        metrics[a] = ambiguity.ground_truth_metrics(res["ambiguity"], label[a]["diff_fraction"])
        metrics[a]["orientation_median_error_deg"] = heldout[a]["heldout_median_error_deg"]
        metrics[a]["mean_renders_per_view"] = float(res["renders"].mean())
        metrics[a]["mean_raw_similarity"] = float(res["raw_similarity"].mean())
        report.rank_pairs(a, names, res, label[a], mesh, settings, ctx.out / f"pairs_{a}.png")
    keys = (
        "spearman_gt",
        "mean_ambiguity_nondiscriminative",
        "mean_ambiguity_discriminative",
        "orientation_median_error_deg",
    )
    finite = lambda k: [metrics[a][k] for a in names if np.isfinite(metrics[a][k])]
    metrics["group_mean"] = {k: float(np.mean(finite(k))) if finite(k) else float("nan") for k in keys}
    store.write_json(ctx.out / "metrics.json", metrics)
    histories, found = ({a: results[a][k] for a in names} for k in ("history", "ambiguity"))
    report.ambiguity_curves(histories, found, c.normalize, ctx.out / "ambiguity.png")
    return metrics
