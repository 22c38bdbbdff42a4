"""Classifier training speed, inference step latency, and the wall time of every stage.

Needs the group's artifacts up to ``active`` (built if missing, with the chosen preset). Trains
the classifier for ``--steps`` batches on the split's views to measure images/s, times
``ActiveClassifier.step`` on recorded frames (median of ``--frames``, after a few untimed steps;
the first step after loading is given apart), and reads every stage's
wall time from its manifest. Prints figures; asserts nothing.
"""

import argparse
import time

import numpy as np

from aoc_core.active import inference, nbv
from aoc_core.data import bop, store
from aoc_core.perception import classifier, encoders
from aoc_core.runner.pipeline import run_pipeline
from aoc_core.sim import render
from bench.common import ROOT, config, python_loop_s, record, train_classifier

WARM_UP = 5  # steps run before the timed ones, by each classifier
REPEATS = 3  # turns of every run through the frames


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", default="foodboxes")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. classifier.arch=mobilenet")
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    cfg = config(f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}", *args.overrides)
    out = {
        o.stage: o
        for o in run_pipeline(cfg, ROOT / "pipeline.yaml", target="active", progress=True, trainer=dict(cfg.trainer))
    }

    # classifier training images/s: a short real training on the split's views
    c = cfg.classifier
    settings = render.settings_of(out["render"].path)
    stats = train_classifier(cfg, {k: out[k].path for k in ("render", "split", "cleanup")}, args.steps)

    # inference step latency on recorded active frames, per policy: the whole step, and its parts
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    cands = nbv.Candidates.from_scene(sc)
    frames = [sc.frame(i) for i in sc.im_ids[: args.frames]]
    a = cfg.active
    runs = {
        "paper, one thread (the default)": ("paper", 1, "coarse"),
        "belief, threads=None: torch on every core": ("belief", None, "coarse"),
        "belief, one thread, box_pass=fine": ("belief", 1, "fine"),
        "belief, one thread (the default)": ("belief", 1, "coarse"),
    }
    clfs, first = {}, {}
    for name, (pol, threads, box_pass) in runs.items():
        clf = clfs[name] = inference.ActiveClassifier.from_artifacts(
            paths,
            top_k=a.top_k,
            policy=pol,
            threshold=a.threshold,
            confidence=a.confidence,
            min_gain=a.min_gain,
            max_moves=a.max_moves,
            threads=threads,
            box_pass=box_pass,
        )
        for i, f in enumerate(frames[:WARM_UP]):  # warm-up, not in the medians: a robot's loop runs for many steps
            t0 = time.perf_counter()
            clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
            if i == 0:
                first[name] = (
                    time.perf_counter() - t0
                )  # the first call: TorchScript's optimising runs, the codebooks paged in
        clf.reset()
    # each run steps through the frames alone, as a robot's loop would (its codebooks warm in the
    # caches), and the runs take turns REPEATS times, so that the machine's changes of speed hit them alike
    times, observe, decide = ({name: [] for name in runs} for _ in range(3))
    for _ in range(REPEATS):
        for name, clf in clfs.items():
            for n, f in enumerate(frames):
                position = f.object_position()
                if n % (a.max_moves + 1) == 0:
                    clf.reset()  # a new object every max_moves + 1 views: the belief holds up to that many
                t0 = time.perf_counter()
                obs = clf.observe(f.rgb, f.K, f.R_w2c, f.t_w2c, position)
                t1 = time.perf_counter()
                clf.decide(obs, cands, position)
                t2 = time.perf_counter()
                times[name].append(t2 - t0)
                observe[name].append(t1 - t0)
                decide[name].append(t2 - t1)
    median = lambda x: 1000 * float(np.median(x))  # noqa: E731
    latency = {
        name: {
            "step_ms": median(times[name]),
            "observe_ms": median(observe[name]),
            "decide_ms": median(decide[name]),
            "first_step_ms": 1000 * first[name],
        }
        for name in runs
    }
    clf = clfs["belief, one thread (the default)"]
    # where observe spends it (the last classifier: belief, one thread): the crops' encodes and the
    # classifier, as the step runs them (its own compiled copies of the encoder and the head)
    f = frames[0]
    t_obj = f.R_w2c @ f.object_position() + f.t_w2c
    crop = clf.crop(f.rgb, f.K, t_obj)
    parts = {}
    enc, net = clf.step_encoder, clf.step_net
    trunk = enc.trunk_map(crop[None]) if clf.shared else None
    for label, fn in (
        ("crop (incl. the first crop's rough orientation)", lambda: clf.crop(f.rgb, f.K, t_obj)),
        ("encode one crop", lambda: enc.encode(crop[None])),
        (
            "classifier forward" + (" (head on the shared trunk)" if clf.shared else ""),
            (lambda: classifier.predict_trunk(net, trunk))
            if clf.shared
            else (lambda: classifier.predict(net, crop[None])),
        ),
    ):
        ts = []
        for _ in range(10):
            t0 = time.perf_counter()
            with encoders.one_thread():  # as ActiveClassifier runs them (threads=1)
                fn()
            ts.append(time.perf_counter() - t0)
        parts[label] = 1000 * float(np.median(ts))

    walls = {name: store.read_manifest(o.path)["wall_s"] for name, o in out.items()}
    loop_s = python_loop_s()
    print(f"active benchmark: group {args.group}, preset {args.preset}")
    print(
        f"classifier training: {stats['images_per_s']:.1f} images/s "
        f"({args.steps} steps of {c.batch_size}, classifier.arch={c.arch}, "
        f"crops of {settings.size} px)"
    )
    print(f"machine speed: a pure-Python loop of 10^7 additions took {loop_s:.2f} s")
    for name, lat in latency.items():
        print(
            f"step ({name}): {lat['step_ms']:.1f} ms median over {len(frames)} recorded frames x {REPEATS} "
            f"({len(cands)} candidates, "
            f"top-{a.top_k}): observe {lat['observe_ms']:.1f} ms, decide {lat['decide_ms']:.1f} ms; "
            f"the first step after loading {lat['first_step_ms']:.0f} ms"
        )
    for label, ms in parts.items():
        print(f"  {label}: {ms:.1f} ms")
    print(f"{'stage':<14}{'wall s':>9}")
    for name, w in walls.items():
        print(f"{name:<14}{w:>9.1f}")
    print(f"{'total':<14}{sum(walls.values()):>9.1f}")
    record(
        {
            "classifier_arch": c.arch,
            "classifier_train_img_per_s": round(stats["images_per_s"], 1),
            "inference_step_ms": {n: {k: round(v, 1) for k, v in lat.items()} for n, lat in latency.items()},
            "observe_parts_ms": {k: round(v, 1) for k, v in parts.items()},
            "python_loop_1e7_s": round(loop_s, 2),
            "stage_wall_s": {k: round(v, 1) for k, v in walls.items()},
        }
    )


if __name__ == "__main__":
    main()
