"""The classifier's training beside a CPU-bound neighbour, as on a robot PC that runs other work.

The neighbour is ``nice -n 19 python -c 'while True: pass'`` in a session of its own, as a job
started from another terminal is: Linux then shares the CPU between the sessions whatever their
nice values. Each run is a fresh process that trains the group's classifier for ``--steps``
batches (the config's ``classifier.max_steps`` by default) on the split's views, as the stage does,
into a temporary folder (the group's artifacts are not touched):

- quiet: nothing else running;
- beside the neighbour, torch's threads following the free cores (the default);
- with ``--fixed``: beside the neighbour, the threads fixed (the fit's thread callback switched
  off in that process), to show what it saves.

Prints each run's seconds, the ratio to the quiet run and the steps run on each number of torch
threads. Needs the group's artifacts up to ``split`` (built if missing). Asserts nothing.
"""

import argparse
import json
import os
import subprocess
import sys

from bench.common import ROOT, built, config, python_loop_s, record, train_classifier


def train(args) -> dict:
    """The child: one training run as the classifier stage does it; prints its figures as JSON."""
    from aoc_core.perception import training

    if args.fixed:  # the baseline: torch keeps the threads it started with
        training._FitThreads.on_train_batch_start = lambda *a: None

    cfg = config(f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}")
    steps = args.steps or cfg.classifier.max_steps
    stats = train_classifier(cfg, built(cfg, "split"), steps)
    return {"seconds": stats["seconds"], "steps": steps, "steps_at_threads": stats["steps_at_threads"]}


def run_child(args, neighbour: bool, fixed: bool) -> dict:
    cmd = [sys.executable, "-m", "bench.bench_neighbour", "--child", "--group", args.group]
    cmd += ["--preset", args.preset, "--artifacts", args.artifacts, "--steps", str(args.steps)]
    cmd += ["--fixed"] if fixed else []
    spin = None
    if neighbour:
        spin = subprocess.Popen(
            ["nice", "-n", "19", sys.executable, "-c", "while True: pass"], start_new_session=True, cwd=ROOT
        )
    try:
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
    finally:
        if spin is not None:
            spin.kill()
            spin.wait()
    return json.loads(done.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--group", default="foodboxes")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument("--steps", type=int, default=0, help="training steps (0: the config's classifier.max_steps)")
    ap.add_argument("--fixed", action="store_true", help="also run beside the neighbour with the threads fixed")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(train(args)))
        return
    built(config(f"group={args.group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}"), "split")
    runs = {"quiet": (False, False), "beside the neighbour": (True, False)}
    if args.fixed:
        runs["beside the neighbour, threads fixed"] = (True, True)
    loop_s = python_loop_s()
    res = {name: run_child(args, *how) for name, how in runs.items()}
    quiet = res["quiet"]["seconds"]
    print(f"classifier training beside a CPU-bound neighbour: group {args.group}, preset {args.preset}")
    print(f"machine: {os.cpu_count()} cores; a pure-Python loop of 10^7 additions took {loop_s:.2f} s before")
    print(f"{'run':<38}{'seconds':>9}{'x quiet':>9}  steps on 1 / 2 / ... torch threads")
    for name, r in res.items():
        at = " / ".join(f"{v} on {k}" for k, v in r["steps_at_threads"].items()) or "not followed"
        print(f"{name:<38}{r['seconds']:>9.1f}{r['seconds'] / quiet:>9.2f}  {r['steps']} steps: {at}")
    record({"neighbour": {name: {k: r[k] for k in ("seconds", "steps_at_threads")} for name, r in res.items()}})


if __name__ == "__main__":
    main()
