"""Compact codebooks (``active.codebook_dims``, ``active.codebook_dtype``): what they cost and save.

For every group given, on every recorded frame of its ``test_active`` split, each frame the first
view of an object: the decision of ``ActiveClassifier.step`` with the codebooks as the codebook
stage wrote them, and with their rows in fewer principal directions of the group's rows, in
float32, float16 or int8 (``--variants``, :mod:`aoc_core.perception.compact`). Prints, per group and
variant: the bytes of one object's rows, how often the decision is the same (kind, label, next
pose), the largest change of the confidence and of the view's ambiguity, how often the best
hypothesis is the same codebook entry, the step's median latency on one core (over ``--timed``
frames, three turns), and the time a classifier takes to load (the basis is fitted then).

Needs the groups' ``classifier`` and ``record`` artifacts (built if missing). The active figures themselves
come from ``make active ARGS='active.codebook_dims=1024 active.codebook_dtype=float16'`` and
``make results`` with the same ARGS. Asserts nothing.
"""

import argparse
import time

import numpy as np

from aoc_core.active import inference
from aoc_core.perception import compact
from aoc_core.sim import geometry, render
from bench.common import ROOT, built, codebook_variant, config, python_loop_s, record, recorded_frames

FULL = (None, "float32", None)  # the codebooks as the codebook stage wrote them
STAGES = ("cleanup", "render", "encoder", "codebook", "rank", "classifier")


def decisions(clf, frames) -> tuple[list, list]:
    """Each frame's decision as the first view of an object, and the step's seconds."""
    out, secs = [], []
    for f, cands in frames:
        clf.reset()
        t0 = time.perf_counter()
        d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
        secs.append(time.perf_counter() - t0)
        out.append(d)
    return out, secs


def best(d) -> tuple:
    return max(d.hypotheses, key=lambda h: h[2])


def compare(full: list, other: list) -> dict:
    pairs = list(zip(full, other))
    same = [a.kind == b.kind and a.label == b.label and a.next_index == b.next_index for a, b in pairs]
    top = [best(a)[0] == best(b)[0] and geometry.rotation_angle_deg(best(a)[1], best(b)[1]) < 1e-3 for a, b in pairs]
    conf = [abs(a.confidence - b.confidence) for a, b in pairs if a.confidence is not None and b.confidence is not None]
    return {
        "same_decision": float(np.mean(same)),
        "same_best_entry": float(np.mean(top)),
        "max_confidence_change": float(max(conf, default=0.0)),
        "max_ambiguity_change": float(max(abs(a.ambiguity - b.ambiguity) for a, b in pairs)),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", default="foodboxes,bottles")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument(
        "--variants",
        default="none/int8,none/int8/0,1024/float16,512,none/float16",
        help="dims[/dtype[/refine]], comma-separated (refine 0: no shortlist scored again)",
    )
    ap.add_argument("--timed", type=int, default=60, help="frames whose steps are timed")
    ap.add_argument("--frames", type=int, default=None, help="that many recorded frames, spread evenly (default: all)")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides")
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    variants = [codebook_variant(v) for v in args.variants.split(",")]
    print(f"machine speed: a pure-Python loop of 10^7 additions took {python_loop_s():.2f} s")
    figures = {}
    for group in args.groups.split(","):
        cfg = config(f"group={group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}", *args.overrides)
        out = built(cfg, "classifier", "record")
        paths = {k: out[k] for k in STAGES}
        options = inference.options_from_config(cfg.active, cfg.split.threshold)
        frames = recorded_frames(out["record"], args.frames)
        clfs, fit_s = {}, {}
        for d in [FULL, *variants]:
            t0 = time.perf_counter()
            clfs[d] = inference.ActiveClassifier.from_artifacts(
                paths,
                verify=False,
                **(options | {"codebook_dims": d[0], "codebook_dtype": d[1], "codebook_refine": d[2]}),
            )
            fit_s[d] = time.perf_counter() - t0
            decisions(clfs[d], frames[:3])  # warm-up: TorchScript's optimising runs, the rows paged in
        full = decisions(clfs[FULL], frames)[0]
        rows = {d: compare(full, decisions(clfs[d], frames)[0]) for d in variants}
        step_ms = {d: [] for d in [FULL, *variants]}
        for _ in range(3):  # turns on the first frames, so that the machine's changes of speed hit every variant alike
            for d in [FULL, *variants]:
                step_ms[d].append(1000 * np.median(decisions(clfs[d], frames[: args.timed])[1]))
        row_bytes = {d: int(np.mean([compact.nbytes(b) for b in clfs[d].codebooks])) for d in [FULL, *variants]}
        encoder_dims = clfs[FULL].codebooks[0].embeddings.shape[1]
        print(
            f"\n{group}: {len(frames)} recorded frames, {len(clfs[FULL].names)} objects, encoder rows of {encoder_dims}"
        )
        print(f"{'dims':>6}{'type':>8}{'refine':>8}{'MB/object':>11}{'smaller':>9}{'same decision':>15}"
              f"{'same best':>11}{'max d conf':>12}{'max d amb':>11}{'step ms':>9}{'load s':>8}")  # fmt: skip
        for d in [FULL, *variants]:
            r = rows.get(d, {"same_decision": 1.0, "same_best_entry": 1.0, "max_confidence_change": 0.0,
                             "max_ambiguity_change": 0.0})  # fmt: skip
            print(
                f"{d[0] or encoder_dims:>6}{d[1]:>8}{clfs[d].refine:>8}{row_bytes[d] / 1e6:>11.1f}"
                f"{row_bytes[FULL] / row_bytes[d]:>8.0f}x"
                f"{r['same_decision']:>15.3f}{r['same_best_entry']:>11.3f}{r['max_confidence_change']:>12.4f}"
                f"{r['max_ambiguity_change']:>11.4f}{np.median(step_ms[d]):>9.1f}{fit_s[d]:>8.1f}"
            )
            figures[f"{group}_{d[0] or encoder_dims}_{d[1]}_r{clfs[d].refine}"] = {
                "row_bytes_per_object": row_bytes[d],
                "step_ms": round(float(np.median(step_ms[d])), 1),
                "load_s": round(fit_s[d], 1),
                **{k: round(v, 4) for k, v in r.items()},
            }
    print(f"\nmachine speed: a pure-Python loop of 10^7 additions took {python_loop_s():.2f} s")
    record({"codebook_dims": figures})


if __name__ == "__main__":
    main()
