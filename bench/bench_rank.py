"""Descent search: the reference code's schedule against the project's default, on the same views.

Needs the group's artifacts up to ``codebook`` (built if missing, with the chosen preset). For
``--views`` label views of the first object against the second: renders per view and mean final
similarity of each schedule (the default also without its same-pose start, so the search itself is
compared on equal terms). Also prints AAE training images/s and codebook views/s from the
manifests. Prints figures; asserts nothing.
"""

import argparse
import dataclasses
import time

import numpy as np

from aoc_core.data import artifacts, store
from aoc_core.perception import ambiguity, encoders
from aoc_core.runner.pipeline import run_pipeline
from aoc_core.sim import geometry, render
from bench.common import ROOT, config, record


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", default="foodboxes")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument("--views", type=int, default=20)
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    cfg = config(f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}")
    out = {
        o.stage: o
        for o in run_pipeline(cfg, ROOT / "pipeline.yaml", target="codebook", progress=True, trainer=dict(cfg.trainer))
    }
    listing = artifacts.objects(out["render"].path)
    a, b = listing[0]["name"], listing[1]["name"]
    settings = render.settings_of(out["render"].path)
    encoder = encoders.load(out["encoder"].path)
    dirs = geometry.fibonacci_directions(cfg.rank.n_directions)
    pick = np.linspace(0, len(dirs) - 1, args.views).round().astype(int)
    R = geometry.look_at_rotation(dirs[pick])
    z = encoder.encode(render.render_range(artifacts.mesh_file(out["cleanup"].path, a), None, settings, R)["rgb"])
    job = {
        "mesh": artifacts.mesh_file(out["cleanup"].path, b),
        "settings": settings,
        "encoder": out["encoder"].path,
        "codebook": artifacts.codebook_path(out["codebook"].path, b),
        "z": z,
        "R": R,
        "start": 0,
    }
    rows = {}
    default = ambiguity.schedule_from(cfg.rank)
    schedules = {"reference": ambiguity.REFERENCE_SCHEDULE, "default": default}
    if default.same_pose:
        schedules["no same-pose"] = dataclasses.replace(default, same_pose=False)
    for label, sched in schedules.items():
        t0 = time.perf_counter()
        res = ambiguity.search_range(job | {"schedule": sched})
        rows[label] = {
            "renders_per_view": float(res["renders"].mean()),
            "mean_final_similarity": float(res["sim"].mean()),
            "mean_start_similarity": float(res["history"][:, 0].mean()),
            "seconds": time.perf_counter() - t0,
        }
    train = store.read_manifest(out["encoder"].path)
    cb = store.read_manifest(out["codebook"].path)
    cb_views = sum(v["entries"] + v["heldout_views"] for v in cb["summary"].values())
    print(f"rank benchmark: group {args.group}, preset {args.preset}, {args.views} label views of {a} against {b}")
    print(f"{'schedule':<14}{'renders/view':>14}{'start sim':>11}{'final sim':>11}{'seconds':>9}{'views/s':>9}")
    for label, r in rows.items():
        print(
            f"{label:<14}{r['renders_per_view']:>14.0f}{r['mean_start_similarity']:>11.4f}{r['mean_final_similarity']:>11.4f}"
            f"{r['seconds']:>9.1f}{args.views / r['seconds']:>9.2f}"
        )
    gap = rows["reference"]["mean_final_similarity"] - rows["default"]["mean_final_similarity"]
    ratio = rows["default"]["renders_per_view"] / rows["reference"]["renders_per_view"]
    print(f"default / reference renders: {ratio:.3f}; similarity gap (reference - default): {gap:+.4f}")
    if "no same-pose" in rows:
        print(
            "without the same-pose start: gap "
            f"{rows['reference']['mean_final_similarity'] - rows['no same-pose']['mean_final_similarity']:+.4f}"
        )
    trained = (
        f"{train['summary']['images_per_s']:.1f} images/s"
        if "images_per_s" in train["summary"]
        else "none (pretrained)"
    )
    print(
        f"encoder {cfg.encoder.kind}: training {trained}, stage {train['wall_s']:.1f} s; "
        f"codebook: {cb_views / cb['wall_s']:.1f} views/s (render + encode)"
    )
    record(
        {
            "rank_renders_per_view": rows["default"]["renders_per_view"],
            "rank_reference_renders_per_view": rows["reference"]["renders_per_view"],
            "rank_mean_final_similarity": rows["default"]["mean_final_similarity"],
            "rank_reference_mean_final_similarity": rows["reference"]["mean_final_similarity"],
            "rank_label_views_per_s": round(args.views / rows["default"]["seconds"], 3),
            "rank_reference_label_views_per_s": round(args.views / rows["reference"]["seconds"], 3),
            "encoder": cfg.encoder.kind,
            "encoder_stage_s": train["wall_s"],
            "codebook_views_per_s": round(cb_views / cb["wall_s"], 1),
        }
    )


if __name__ == "__main__":
    main()
