"""The cost of a catalogue: one step's latency and the process's memory against the groups it knows.

For the first 1, 2, ... of ``--groups`` (``--counts``), with the codebooks as written and compact
(``--codebooks``: dims[/dtype], as ``make bench-codebook``), a fresh process pinned to one core
loads what a robot program loads (:func:`aoc.groups.grouped_active_classifier`; one group:
:func:`aoc.app.active_classifier`) and steps through recorded frames of every group it knows,
each frame the first view of an object. Prints, per point: the median and p90 step, the resident
memory after loading (and its peak), and how often the step took the object for its own group;
then the fitted exponents of step and memory against the number of objects, and a log-log plot
(``<artifacts>/_bench/scale.png``).

Then the build's cost against the grid sizes (``--build``): for ``render.n_directions``,
``codebook.n_directions`` and ``rank.n_directions`` at ``--factors`` of the preset's value, the
stage those directions belong to is rebuilt alone (``force``), in a fresh process, on the first
group; its wall time is read from the artifact's manifest. Printed with the fitted exponent and
plotted (``<artifacts>/_bench/build.png``). The other stages of a build do not change with these
grids, except by the inputs they read.

Needs each group's artifacts up to ``classifier`` (``make classifier GROUP=<g>``) and, for its
frames, its recordings (``make record``): a group without them is loaded and searched, and the
frames are the other groups'. The group classifiers it trains when missing (``make groups``).
Asserts nothing.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, codebook_variant, python_loop_s, record, recorded_frames

# the six example groups, then generated pairs (conf/group/catalogue/) up to ten groups, 21 objects
SCALE_GROUPS = (
    "foodboxes", "bottles", "mustard_ideal", "three_boxes", "example_files", "rescanned",
    "catalogue/honey_boxes", "catalogue/sauce_bottles", "catalogue/tall_boxes", "catalogue/soda_bottles",
)  # fmt: skip
FRAMES_PER_GROUP = 30  # recorded frames of each group, round robin
WARM_UP = 5


def _rss_mb() -> tuple[float, float]:
    """(resident, peak resident) of this process, MB."""
    status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return int(status["VmRSS"].split()[0]) / 1024, int(status["VmHWM"].split()[0]) / 1024


def child(groups: list[str], preset: str, artifacts: str, dims: int | None, dtype: str, refine: int | None) -> dict:
    """One point, in this process: load, then step through every group's frames on one core."""
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from aoc.app import active_classifier, artifact_paths
    from aoc.groups import grouped_active_classifier
    from aoc_core.sim import render

    render.choose_gl_platform("auto")
    overrides = (f"artifacts_dir={artifacts}",)
    books = {"codebook_dims": dims, "codebook_dtype": dtype, "codebook_refine": refine}
    t0 = time.perf_counter()
    if len(groups) > 1:
        clf = grouped_active_classifier(groups, preset, overrides, **books)
    else:
        clf = active_classifier(groups[0], preset, overrides, **books)
    load_s = time.perf_counter() - t0
    rss_loaded = _rss_mb()
    frames = []
    for g in groups:
        rec, built = artifact_paths(g, preset, "record", list(overrides))["record"]
        if built:  # a group without recordings is loaded and searched, and lends no frames
            frames.append([(g, f, c) for f, c in recorded_frames(rec, FRAMES_PER_GROUP)])
    frames = [f for tup in zip(*frames) for f in tup]  # round robin over the groups
    secs, right, taken = [], [], []
    for n, (g, f, cands) in enumerate(frames[:WARM_UP] + frames):
        clf.reset()
        t0 = time.perf_counter()
        d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
        if n >= WARM_UP:
            secs.append(time.perf_counter() - t0)
            right.append(d.group == g if len(groups) > 1 else True)
            taken.append((g, d.group if len(groups) > 1 else g))
    objects = sum(len(m.names) for m in clf.members.values()) if len(groups) > 1 else len(clf.names)
    return {
        "groups": len(groups),
        "objects": objects,
        "codebook_dims": dims,
        "codebook_dtype": dtype,
        "codebook_refine": (next(iter(clf.members.values())) if len(groups) > 1 else clf).refine,
        "step_ms": 1000 * float(np.median(secs)),
        "step_p90_ms": 1000 * float(np.percentile(secs, 90)),
        "rss_mb": rss_loaded[0],
        "peak_rss_mb": _rss_mb()[1],
        "load_s": load_s,
        "group_accuracy": float(np.mean(right)),
        "group_accuracy_per_group": {
            g: float(np.mean([t == g for s, t in taken if s == g])) for g in groups if any(s == g for s, _ in taken)
        },
        "taken_for": {g: sorted({t for s, t in taken if s == g and t != g}) for g in groups},
        "frames": len(secs),
    }


def ensure_group_classifier(names: list[str], preset: str, artifacts: str) -> None:
    from aoc.groups import locate

    if not locate(names, preset, [f"artifacts_dir={artifacts}"])[1]:
        subprocess.run(
            [sys.executable, "-m", "aoc.groups", f"preset={preset}", f"groups=[{','.join(names)}]",
             f"artifacts_dir={artifacts}"],
            check=True, cwd=ROOT,
        )  # fmt: skip


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only: no screen on a robot PC or in CI
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for variant in dict.fromkeys(_variant(p) for p in points):
        mine = [p for p in points if _variant(p) == variant]
        label = variant if variant != "all/float32" else "codebooks as written"
        for ax, key in zip(axes, ("step_ms", "rss_mb")):
            ax.loglog([p["objects"] for p in mine], [p[key] for p in mine], "o-", label=label)
    for ax, title in zip(axes, ("median step, one core (ms)", "resident memory after loading (MB)")):
        ax.set_xlabel("objects the robot knows")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_point(group: str, preset: str, artifacts: str, param: str, value: int) -> dict:
    """Rebuild the stage that ``param`` belongs to with ``param=value``, alone, in a fresh process."""
    from aoc.app import artifact_paths
    from aoc_core.data import store

    stage = param.split(".")[0]
    overrides = [f"artifacts_dir={artifacts}", f"{param}={value}"]
    subprocess.run(
        [sys.executable, "-m", "aoc.run", f"group={group}", f"preset={preset}", f"target={stage}", f"force={stage}",
         f"workers={len(os.sched_getaffinity(0))}", "progress=false", *overrides],  # as make runs it
        check=True, cwd=ROOT, stdout=subprocess.DEVNULL,
        env={k: v for k, v in os.environ.items() if k != "AOC_ARGS"},  # make's ARGS are this bench's, not the stage's
    )  # fmt: skip
    folder = artifact_paths(group, preset, stage, overrides)[stage][0]
    seconds = store.read_manifest(folder)["wall_s"]
    return {"param": param, "value": value, "stage": stage, "seconds": seconds}


def build_curves(group: str, preset: str, artifacts: str, params: list[str], factors: list[float]) -> list[dict]:
    from aoc.app import compose

    cfg = compose(group, preset, [f"artifacts_dir={artifacts}"])
    points = []
    for param in params:
        stage, key = param.split(".", 1)
        default = int(cfg[stage][key])
        for f in factors:
            points.append(build_point(group, preset, artifacts, param, max(1, round(default * f))))
            p = points[-1]
            print(f"{group}: {param}={p['value']:<5} {p['stage']} stage {p['seconds']:.1f} s")
    print(f"\n{'grid':<24}{'directions':>11}{'stage s':>9}")
    for p in points:
        print(f"{p['param']:<24}{p['value']:>11}{p['seconds']:>9.1f}")
    for param in params:
        mine = [p for p in points if p["param"] == param]
        if len(mine) > 1:
            slope = np.polyfit(np.log([p["value"] for p in mine]), np.log([p["seconds"] for p in mine]), 1)[0]
            print(f"{param}: {mine[0]['stage']} time ~ directions^{slope:.2f}")
    return points


def plot_build(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    for param in dict.fromkeys(p["param"] for p in points):
        mine = [p for p in points if p["param"] == param]
        ax.loglog([p["value"] for p in mine], [p["seconds"] for p in mine], "o-", label=f"{param} ({mine[0]['stage']})")
    ax.set_xlabel("directions")
    ax.set_title("stage wall time (s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _variant(p: dict) -> str:
    """A point's codebooks: ``dims/dtype``, and ``+refine`` when a shortlist is scored again."""
    refine = p.get("codebook_refine") or 0
    return f"{p['codebook_dims'] or 'all'}/{p['codebook_dtype']}" + (f"+{refine}" if refine else "")


def step_curves(names: list[str], counts: list[int], variants: list, preset: str, artifacts: str) -> list[dict]:
    """The step and memory points, one fresh process each, with their table, exponents and plot."""
    points = []
    for n in counts:
        if n > 1:
            ensure_group_classifier(names[:n], preset, artifacts)
        for d, dtype, refine in variants:
            spec = json.dumps({"groups": names[:n], "dims": d, "dtype": dtype, "refine": refine})
            out = subprocess.run(
                [sys.executable, "-m", "bench.bench_scale", "--preset", preset, "--artifacts", artifacts,
                 "--child", spec],
                check=True, cwd=ROOT, capture_output=True, text=True,
                env=os.environ | {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
            )  # fmt: skip
            points.append(json.loads(out.stdout.strip().splitlines()[-1]))
            p = points[-1]
            print(
                f"{n:>2} groups, {p['objects']:>2} objects, codebooks {_variant(p)}: step {p['step_ms']:.1f} ms "
                f"(p90 {p['step_p90_ms']:.1f}), {p['rss_mb']:.0f} MB resident (peak {p['peak_rss_mb']:.0f}), "
                f"group right on {p['group_accuracy']:.3f} of {p['frames']} frames, loaded in {p['load_s']:.1f} s"
            )
    print(f"\n{'codebooks':>13}{'objects':>9}{'step ms':>9}{'p90 ms':>8}{'MB':>7}{'group acc':>11}")
    for p in points:
        print(
            f"{_variant(p):>13}{p['objects']:>9}{p['step_ms']:>9.1f}{p['step_p90_ms']:>8.1f}"
            f"{p['rss_mb']:>7.0f}{p['group_accuracy']:>11.3f}"
        )
    for p in points:
        if p["groups"] > 1:
            print(f"\n{p['groups']} groups, codebooks {_variant(p)}: group right per group")
            for g, share in p["group_accuracy_per_group"].items():
                wrong = ", ".join(p["taken_for"][g])
                print(f"  {g:<28}{share:.3f}" + (f"  (else taken for {wrong})" if wrong else ""))
    for variant in dict.fromkeys(_variant(p) for p in points):
        mine = [p for p in points if _variant(p) == variant]
        if len(mine) > 1:
            x = np.log([p["objects"] for p in mine])
            fit = {k: float(np.polyfit(x, np.log([p[k] for p in mine]), 1)[0]) for k in ("step_ms", "rss_mb")}
            print(f"codebooks {variant}: step ~ objects^{fit['step_ms']:.2f}, memory ~ objects^{fit['rss_mb']:.2f}")
    path = Path(artifacts) / "_bench" / "scale.png"
    plot(points, path)
    print(f"plot: {path}")
    return points


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", default=",".join(SCALE_GROUPS))
    ap.add_argument("--counts", default="1,2,5,10")
    ap.add_argument("--codebooks", default="none,512/int8", help="dims[/dtype[/refine]], comma-separated")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument(
        "--build",
        default="render.n_directions,codebook.n_directions,rank.n_directions",
        help="grids whose stage is rebuilt at --factors of their size ('' for none)",
    )
    ap.add_argument("--factors", default="0.25,0.5,1")
    ap.add_argument("--steps", default="yes", choices=("yes", "no"), help="the step and memory points")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        spec = json.loads(args.child)
        print(
            json.dumps(child(spec["groups"], args.preset, args.artifacts, spec["dims"], spec["dtype"], spec["refine"]))
        )
        return
    names = args.groups.split(",")
    print(f"machine speed: a pure-Python loop of 10^7 additions took {python_loop_s():.2f} s")
    figures = {}
    if args.steps == "yes":
        counts = [int(c) for c in args.counts.split(",")]
        variants = [codebook_variant(v) for v in args.codebooks.split(",")]
        figures["scale"] = step_curves(names, counts, variants, args.preset, args.artifacts)
    if args.build:
        factors = [float(f) for f in args.factors.split(",")]
        figures["build"] = build_curves(names[0], args.preset, args.artifacts, args.build.split(","), factors)
        path = Path(args.artifacts) / "_bench" / "build.png"
        plot_build(figures["build"], path)
        print(f"plot: {path}")
    print(f"machine speed: a pure-Python loop of 10^7 additions took {python_loop_s():.2f} s")
    record(figures)


if __name__ == "__main__":
    main()
