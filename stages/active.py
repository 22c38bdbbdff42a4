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

from aoc_core.active import policy
from aoc_core.data import artifacts, report, store
from aoc_core.runner import shards
from aoc_core.sim import recording, render

# the evaluation (the classifier: torch, Lightning) is imported where the stage runs: the runner
# imports every stage to read its declarations, and a dry run or a cached stage should not pay ~10 s

NAME = "active"
VERSION = 2
PARAMS = ["active", *(f"record.{k}" for k in recording.PICTURE_KEYS), "split.threshold", "seed"]
OUTPUTS = ["metrics.json", "trials.csv", "offline.csv", "offline.png", "moves.png"]  # checked before it publishes
OPTIONAL = ["trial.png"]  # a few trials that moved, when there are


def spec(ctx) -> dict:
    """What every work unit of the evaluation needs (:mod:`aoc_core.active.jobs`), as plain data."""
    return {
        "inputs": {k: str(v) for k, v in dict(ctx.inputs).items()},  # every input: the classifier reads most
        "active": store.plain(ctx.cfg.active),
        "record": store.plain(ctx.cfg.record),
        "trusted_below": float(ctx.cfg.split.threshold),
        "seed": int(ctx.cfg.seed),
        "gl_platform": ctx.gl_platform,
    }


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    a, job = ctx.cfg.active, spec(ctx)
    off, off_rows = offline(ctx, job)
    on, rows, shown = online(ctx, job)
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


def offline(ctx, job: dict) -> tuple[dict, list[dict]]:
    from aoc_core.active import evaluation, jobs

    a = ctx.cfg.active
    r = artifacts.recorded_reach(ctx.inputs["reachability"])
    reach = {(int(s), int(i)): bool(ok) for s, i, ok in zip(r["scene"][:], r["im_id"][:], r["reachable"][:])}
    work = jobs.offline_units(job, artifacts.recorded_scenes(ctx.inputs["record"]), reach)
    tallies, views = [], sum(u["views"] for u in work)
    with tqdm(total=views, desc="active (offline)", unit="view", disable=not ctx.progress) as bar:
        for unit, tally in zip(work, shards.map_units(jobs.offline_unit, work, ctx.workers)):
            bar.update(unit["views"])
            tallies += [tally] if tally is not None else []
    return evaluation.offline_summary(tallies, a.offline.thresholds, a.offline.random_runs)


def online(ctx, job: dict):
    from aoc_core.active import evaluation, jobs

    a = ctx.cfg.active
    work = jobs.online_units(job)
    results = []
    with tqdm(total=a.online.trials, desc="active (online)", unit="trial", disable=not ctx.progress) as bar:
        for unit, part in zip(work, shards.map_units(jobs.online_unit, work, ctx.workers)):
            bar.update(len(unit["indices"]))
            results += part
    return evaluation.online_summary(results, list(policy.POLICIES), a.policy, a.max_moves, a.online.detected)
