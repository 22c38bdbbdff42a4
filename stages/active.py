"""Stage ``active``: active classification, evaluated offline on the recordings and online in
simulation, every policy against a random next view and against not moving.

The evaluation is :mod:`aoc_core.active.evaluation`; this stage hands it the group's
:class:`~aoc_core.active.inference.ActiveClassifier` (the one a robot program gets), the recorded
``test_active`` scenes with their reachable poses (offline), and ``active.online.trials`` seeded
trials on the recording scene (online, rendered by ``record.renderer`` as the recordings are). The
policies (:mod:`aoc_core.active.policy`): ``paper`` and ``belief``; ``active.policy`` names the one
reported under the top-level keys (``online_accuracy`` ...), and each is reported under
``policies.<name>``. Calibration of the final class probability per policy: expected calibration
error (10 bins) and negative log-likelihood.

Writes ``metrics.json``, ``trials.csv`` (one row per online trial and policy), ``offline.csv``
(one row per recorded start and policy: path and answer), ``offline.png`` (success vs stop
threshold), ``moves.png`` (online accuracy vs number of moves per policy) and ``trial.png``.
"""

import csv

from tqdm import tqdm

from aoc_core.active import evaluation, inference, nbv, policy
from aoc_core.data import artifacts, report, store
from aoc_core.sim import recording, render, scene

NAME = "active"
VERSION = 2
PARAMS = ["active", *(f"record.{k}" for k in recording.PICTURE_KEYS), "split.threshold", "seed"]
OUTPUTS = ["metrics.json", "trials.csv", "offline.csv", "offline.png", "moves.png"]  # checked before it publishes
OPTIONAL = ["trial.png"]  # a few trials that moved, when there are


def make_classifier(ctx) -> inference.ActiveClassifier:
    """The ActiveClassifier a robot program gets for this config (and ``make serve`` serves)."""
    return inference.ActiveClassifier.from_artifacts(
        ctx.inputs,
        verify=False,  # the runner checked every input before the stage began
        **inference.options_from_config(ctx.cfg.active, ctx.cfg.split.threshold),
    )


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    a = ctx.cfg.active
    clf = make_classifier(ctx)
    opts = inference.policy_options(ctx.cfg.active, ctx.cfg.split.threshold)
    pols = {n: policy.make(n, **opts) for n in policy.POLICIES}
    off, off_rows = offline(ctx, clf, pols)
    on, rows, shown = online(ctx, clf, pols)
    k = list(a.offline.thresholds).index(a.threshold) if a.threshold in a.offline.thresholds else None
    chosen = off["policies"][a.policy]
    metrics = {
        "policy": a.policy,
        "threshold": a.threshold,
        "n_trials": on["n_trials"],
        "offline_nbv_success": chosen["nbv"],
        "offline_random_success": chosen["random"],
        "offline_best_view_success": chosen["best_view"],
        "offline_reachable": {k: chosen[k + "_reachable"] for k in ("nbv", "random", "best_view")}
        | {"starts": off["starts_reachable"]},
        "offline_fused_success": off["paper_fused"][k] if k is not None else None,
        "offline": off,
        **on,
    }
    store.write_json(ctx.out / "metrics.json", metrics)
    for name, table in (("trials.csv", rows), ("offline.csv", off_rows)):
        with open(ctx.out / name, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0]))
            w.writeheader()
            w.writerows(table)
    report.offline_figure(off, a.threshold, ctx.out / "offline.png")
    report.moves_figure(on["policies"], ctx.out / "moves.png")
    if shown:
        sheet = report.contact_sheet([s[1] for s in shown], [s[0] for s in shown], [s[2] for s in shown], scale_to=96)
        sheet.save(ctx.out / "trial.png")
    return {k: metrics[k] for k in metrics if k not in ("offline", "policies")}


def offline(ctx, clf, pols) -> tuple[dict, list[dict]]:
    a = ctx.cfg.active
    scenes = artifacts.recorded_scenes(ctx.inputs["record"])
    r = artifacts.recorded_reach(ctx.inputs["reachability"])
    reach = {(int(s), int(i)): bool(ok) for s, i, ok in zip(r["scene"][:], r["im_id"][:], r["reachable"][:])}
    total = sum(len(s["images"]) for s in scenes.values())
    with tqdm(total=total, desc="active (offline)", unit="view", disable=not ctx.progress) as bar:
        recorded = evaluation.observe_recorded(clf, artifacts.bop_root(ctx.inputs["record"]), scenes, reach, bar=bar)
        out = evaluation.offline(
            clf, pols, recorded, a.threshold, a.offline.thresholds, a.max_moves, a.offline.random_runs, ctx.cfg.seed
        )
    clf.policy = pols[a.policy]
    return out


def online(ctx, clf, pols):
    a, rec = ctx.cfg.active, ctx.cfg.record
    reach = {}
    for n in clf.names:
        g = artifacts.reach(ctx.inputs["reachability"], n)
        c = nbv.Candidates(g["R_w2c"][:], g["t_w2c"][:], g["elevation_deg"][:], g["azimuth_deg"][:])
        reach[n] = c.subset(g["reachable"][:])
    cam = scene.camera_from(rec.camera)
    trials = evaluation.simulated_trials(
        a.online.trials, clf.names, clf.labels, lambda n: _model(ctx, n), reach, cam, rec, ctx.cfg.seed
    )
    with tqdm(total=a.online.trials, desc="active (online)", unit="trial", disable=not ctx.progress) as bar:
        return evaluation.online(
            clf, pols, trials, a.policy, a.threshold, a.max_moves, a.online.detected, on_trial=lambda: bar.update(1)
        )


_MODELS: dict = {}  # loaded once per process; two groups may both have an object called "strawberry"


def _model(ctx, name):
    key = (str(ctx.inputs["objects"]), str(ctx.inputs["cleanup"]), name, ctx.cfg.record.mesh)
    if key not in _MODELS:
        _MODELS[key] = scene.source_model(ctx.inputs["objects"], ctx.inputs["cleanup"], name, ctx.cfg.record.mesh)
    return _MODELS[key]
