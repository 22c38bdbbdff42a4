"""Stage ``compare``: the encoder's similarity (the configured one: ``encoder``) against pixel MSE,
SIFT and a pooled CNN embedding on the rank stage's view pairs (each label view and its best
imitation by another object), and the ranking's stability under other light intensities.

Writes ``metrics.json`` (per object and metric: Spearman correlation with the ambiguity and
with -diff_fraction, the ground truth; per light intensity: Spearman correlation of the encoder's
similarities with those at the default light) and ``compare.png`` (each scaled metric over the
pairs sorted by ambiguity, the paper's 2 x 2 figure).
"""

import numpy as np

from aoc_core.data import artifacts, report, store
from aoc_core.perception import encoders, similarity
from aoc_core.sim import render

NAME = "compare"
VERSION = 1
PARAMS = ["compare"]
OUTPUTS = ["metrics.json", "compare.png"]  # what the runner checks before it publishes


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.compare
    listing = artifacts.objects(ctx.inputs["render"])
    names = [o["name"] for o in listing]
    base = render.settings_of(ctx.inputs["render"])
    encoder = encoders.cached(ctx.inputs["encoder"])
    weights = c.cnn_weights or similarity.packaged_mobilenet_weights()
    cnn = similarity.CnnEmbedder(weights) if weights else None
    mesh = {n: artifacts.mesh_file(ctx.inputs["cleanup"], n) for n in names}
    metrics, curves = {"cnn_weights": str(weights) if weights else None}, {}
    for a in names:
        g = artifacts.rank(ctx.inputs["rank"], a)
        rgb, R, Rm, om = g["rgb"][:], g["R"][:], g["matched_R"][:], g["matched_object"][:]
        amb, diff, enc_sim = g["ambiguity"][:], g["diff_fraction"][:], g["raw_similarity"][:]
        match = np.stack([render.cached_renderer(mesh[names[o]], None, base).render(r).rgb for o, r in zip(om, Rm)])
        scores = {
            "encoder": enc_sim,
            "mse": np.array([similarity.mse_similarity(x, y) for x, y in zip(rgb, match)]),
            "sift": np.array([similarity.sift_similarity(x, y) for x, y in zip(rgb, match)]),
        }
        if cnn is not None:
            scores["cnn"] = np.einsum("nd,nd->n", cnn.embed(rgb), cnn.embed(match))
        metrics[a] = {
            m: {
                "spearman_vs_ambiguity": similarity.spearman(s, amb),
                "spearman_vs_ground_truth": similarity.spearman(s, -diff),
            }
            for m, s in scores.items()
        }
        light = {}
        for power in c.light_intensities:  # the same pairs re-rendered under another light
            za = encoder.encode(
                np.stack([render.cached_renderer(mesh[a], None, base).render(r, light_intensity=power).rgb for r in R])
            )
            vb = [
                render.cached_renderer(mesh[names[o]], None, base).render(r, light_intensity=power)
                for o, r in zip(om, Rm)
            ]
            zb = encoder.encode(np.stack([v.rgb for v in vb]), np.stack([v.mask for v in vb]))
            light[str(power)] = similarity.spearman(np.einsum("nd,nd->n", za, zb), enc_sim)
        metrics[a]["light_stability_spearman"] = light
        curves[a] = (amb, scores)
    report.compare_figure(
        curves, cnn is not None, ctx.out / "compare.png", encoders.spec_of(ctx.inputs["encoder"])["kind"]
    )
    store.write_json(ctx.out / "metrics.json", metrics)
    return metrics
