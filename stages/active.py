"""Stage ``active``: active classification, evaluated offline on the recordings and online in
simulation, every policy against a random next view and against not moving.

Every decision comes from :meth:`aoc_core.inference.ActiveClassifier.decide`, the second half of
the ``step`` a robot calls (:func:`run_loop`: observe the current pose, let the policy decide,
move where it says, until it classifies). The policies (:mod:`aoc_core.policy`): ``paper`` and
``belief``; ``active.policy`` names the one reported under the old keys (``online_accuracy`` ...),
and both are reported under ``policies.<name>``.

*Offline* (the paper's recorded test): in every ``test_active`` scene, from every reachable start
pose, moves go only to reachable recorded poses; each recorded view is observed once (its
picture alone decides what ``observe`` says) and the loop is run from every start for every stop
threshold of the paper policy, for the belief policy, and for a seeded random next view with
either's stop rule (``active.offline.random_runs`` per start), and with the truly least ambiguous
unvisited pose as the next view (``best_view``: the recording's true object and pose decide; what
a next-view choice by ambiguity reaches with that policy's evidence and stop rule if it knew the
truth). Each also over the starts from which some other pose is truly below ``active.threshold``
(``*_reachable``): there a view that shows the difference exists. A run of ``max_moves`` also
gives every smaller budget: the answer after ``b`` moves is the one the loop held there.

*Online*: ``active.online.trials`` trials with a random object, placement and reachable start
pose; at every step the scene is rendered from the current camera pose as in the recordings, by
the same renderer (``record.renderer``: the rasteriser, or the path tracer of the same scene; the
same pose gives the same picture under every policy: a static scene, seeded noise), up to
``active.max_moves`` moves. Policies: paper, belief, a random next view with
``active.policy``'s stop rule, and (``active.online.detected``) ``active.policy`` with the object's
position unknown, found in each view's depth image (:mod:`aoc_core.tabletop`); "no move" is the
first view's classifier answer, "fused" the paper path's posteriors weighted by (1 - ambiguity).
Each trial also logs the true ambiguity of
every view visited (its true object and placement, no estimate) and of the best reachable
candidate: ``online_reachable_unambiguous`` is the share of trials where some reachable pose shows
a view below the threshold at all, a ceiling on what any next-view policy can reach.
Calibration of the final class probability per policy: expected calibration error (10 bins)
and negative log-likelihood.

Writes ``metrics.json``, ``trials.csv`` (one row per online trial and policy), ``offline.csv``
(one row per recorded start and policy: path and answer), ``offline.png`` (success vs stop
threshold), ``moves.png`` (online accuracy vs number of moves per policy) and ``trial.png``.
"""

import csv

import numpy as np
from tqdm import tqdm

from aoc_core import artifacts, bop, inference, nbv, pathtrace, policy, render, report, scene, store
from aoc_core.detection import NoObjectFound

NAME = "active"
VERSION = 2
PARAMS = [
    "active",
    "record.camera",
    "record.noise_std",
    "record.blur_sigma",
    "record.light_intensity",
    "record.ambient",
    "record.table_texture",
    "record.mesh",
    "record.distractors",
    "record.offset_m",
    "record.renderer",
    "record.mitsuba",
    "split.threshold",
    "seed",
]
OUTPUTS = [
    "metrics.json",
    "trials.csv",
    "offline.csv",
    "offline.png",
    "moves.png",
]  # what the runner checks before it publishes


def policy_options(cfg) -> dict:
    """The options of every policy, from the ``active`` config and the classifier's training
    threshold (``split.threshold``: up to which ambiguity the belief trusts a view)."""
    a = cfg.active
    return {
        "threshold": a.threshold,
        "trusted_below": cfg.split.threshold,
        "aggregate": a.aggregate,
        "confidence": a.confidence,
        "min_gain": a.min_gain,
        "classifier_weight": a.classifier_weight,
        "max_moves": a.max_moves,
        "motion_cost": a.motion_cost,
        "evidence": a.evidence,
        "plan": a.plan,
    }


def make_classifier(ctx, name: str | None = None) -> inference.ActiveClassifier:
    """The ActiveClassifier a robot program gets for this config (``name``: another policy)."""
    a = ctx.cfg.active
    return inference.ActiveClassifier.from_artifacts(
        ctx.inputs,
        verify=False,  # the runner checked every input before the stage began
        top_k=a.top_k,
        memory=a.memory,
        policy=name or a.policy,
        **policy_options(ctx.cfg),
    )


def run_loop(clf: inference.ActiveClassifier, pol, start: int, see, candidates: nbv.Candidates, target: np.ndarray):
    """The decision loop from pose ``start``: ``see(i)`` is what :meth:`observe` says at candidate
    ``i``; the policy ``pol`` decides after every view. ``target``: the object's known position
    (None: each view's own estimate, found in its depth image). Returns the poses visited and the
    decision at each."""
    clf.policy = pol
    clf.reset()
    path, decisions = [start], []
    while True:
        obs = see(path[-1])
        d = clf.decide(obs, candidates, obs["target"] if target is None else target)
        decisions.append(d)
        if d.kind == "classify":
            return path, decisions
        path.append(d.next_index)


def answers_by_budget(decisions, budgets) -> list[int]:
    """The class the loop held after ``b`` moves, for every budget ``b`` (its last answer past its end)."""
    return [int(np.argmax(decisions[min(b, len(decisions) - 1)].probs)) for b in budgets]


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    a = ctx.cfg.active
    clf = make_classifier(ctx)
    opts = policy_options(ctx.cfg)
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
        report.contact_sheet([s[1] for s in shown], [s[0] for s in shown], [s[2] for s in shown], scale_to=96).save(
            ctx.out / "trial.png"
        )
    return {k: metrics[k] for k in metrics if k not in ("offline", "policies")}


# ---------------------------------------------------------------------------- offline
def offline(ctx, clf, pols) -> tuple[dict, list[dict]]:
    a = ctx.cfg.active
    root = artifacts.bop_root(ctx.inputs["record"])
    scenes = artifacts.recorded_scenes(ctx.inputs["record"])
    reach = artifacts.recorded_reach(ctx.inputs["reachability"])
    reach = {(int(s), int(i)): bool(r) for s, i, r in zip(reach["scene"][:], reach["im_id"][:], reach["reachable"][:])}
    thresholds, budgets = list(a.offline.thresholds), list(range(a.max_moves + 1))
    paper_t = {t: policy.with_limits(pols["paper"], threshold=t) for t in thresholds}
    wins = {
        "paper": np.zeros((len(thresholds), len(budgets))),
        "paper_random": np.zeros((len(thresholds), len(budgets))),
        "paper_fused": np.zeros(len(thresholds)),
    }
    kinds = ("nbv", "random", "best_view")
    per = {n: {k + part: np.zeros(len(budgets)) for k in kinds for part in ("", "_reachable")} for n in pols}
    n_starts, n_random, n_reach, rows = 0, 0, 0, []
    total = sum(len(s["images"]) for s in scenes.values())
    bar = tqdm(total=total, desc="active (offline)", unit="view", disable=not ctx.progress)
    for sid, info in scenes.items():
        sc = bop.BopScene(bop.scene_folder(root, "test_active", sid))
        ids = [i for i in sc.im_ids if reach[(int(sid), i)]]
        bar.update(len(sc.im_ids) - len(ids))
        if len(ids) < 2:
            continue
        truth = clf.names.index(info["object"])
        cands = nbv.Candidates.from_scene(sc, ids)
        position = sc.frame(ids[0]).object_position()  # the object's known position (it does not move)
        views, true_amb = [], []
        for i in ids:
            f = sc.frame(i)
            clf.reset()
            views.append(clf.observe(f.rgb, f.K, f.R_w2c, f.t_w2c, position))
            true_amb.append(nbv.view_ambiguity(*clf.labels[truth], bop.view_direction(f.gt[0].R_m2c, f.gt[0].t_m2c)))
            bar.update(1)
        see = views.__getitem__
        best_first = np.argsort(true_amb, kind="stable")  # the reference's next views: the truly least ambiguous first
        for start in range(len(ids)):
            n_starts += 1
            shows = bool(np.delete(true_amb, start).min() < a.threshold)  # some other pose truly shows the difference
            n_reach += shows

            def count(name, kind, right, shows=shows):
                per[name][kind] += right
                per[name][kind + "_reachable"] += right * shows

            for name in pols:
                given = policy.GivenNextView(pols[name], best_first)
                count(
                    name,
                    "best_view",
                    np.array(answers_by_budget(run_loop(clf, given, start, see, cands, position)[1], budgets)) == truth,
                )
            for ti, t in enumerate(thresholds):
                path, dec = run_loop(clf, paper_t[t], start, see, cands, position)
                right = np.array(answers_by_budget(dec, budgets)) == truth
                wins["paper"][ti] += right
                wins["paper_fused"][ti] += int(np.argmax(policy.fused_evidence([views[v] for v in path]))) == truth
                if t == a.threshold:
                    count("paper", "nbv", right)
                    rows.append(_offline_row(sid, ids, start, "paper", path, dec, clf.names, truth))
            for name in pols:
                if name != "paper":
                    path, dec = run_loop(clf, pols[name], start, see, cands, position)
                    count(name, "nbv", np.array(answers_by_budget(dec, budgets)) == truth)
                    rows.append(_offline_row(sid, ids, start, name, path, dec, clf.names, truth))
            for r in range(a.offline.random_runs):
                seed = [ctx.cfg.seed, int(sid), start, r]
                n_random += 1
                for ti, t in enumerate(thresholds):
                    _, dec = run_loop(clf, policy.RandomPolicy(paper_t[t], seed), start, see, cands, position)
                    wins["paper_random"][ti] += np.array(answers_by_budget(dec, budgets)) == truth
                    if t == a.threshold:
                        count("paper", "random", np.array(answers_by_budget(dec, budgets)) == truth)
                for name in pols:
                    if name != "paper":
                        _, dec = run_loop(clf, policy.RandomPolicy(pols[name], seed), start, see, cands, position)
                        count(name, "random", np.array(answers_by_budget(dec, budgets)) == truth)
    bar.close()
    if not n_starts:
        raise ValueError("no recorded active scene has two or more reachable poses: check active.robot")
    clf.policy = pols[a.policy]
    return (
        {
            "thresholds": thresholds,
            "extra_moves": budgets,
            "starts": n_starts,
            "random_runs": n_random,
            "nbv": (wins["paper"] / n_starts).tolist(),
            "random": (wins["paper_random"] / max(n_random, 1)).tolist(),
            "paper_fused": (wins["paper_fused"] / n_starts).tolist(),
            "starts_reachable": n_reach,
            "policies": {n: _rates(v, n_starts, n_reach, a.offline.random_runs) for n, v in per.items()},
        },
        rows,
    )


def _rates(v: dict, n_starts: int, n_reach: int, runs: int) -> dict:
    """Counts of right answers by budget -> success rates: over every start (``runs`` random runs
    each) or, for ``*_reachable``, over the starts from which some other pose is truly below the threshold."""
    return {
        k: (
            c / max((n_reach if k.endswith("_reachable") else n_starts) * (runs if k.startswith("random") else 1), 1)
        ).tolist()
        for k, c in v.items()
    }


def _offline_row(sid, ids, start, name, path, decisions, names, truth) -> dict:
    return {
        "scene": int(sid),
        "start_im_id": ids[start],
        "policy": name,
        "path_im_ids": " ".join(str(ids[i]) for i in path),
        "moves": len(path) - 1,
        "predicted": names[int(np.argmax(decisions[-1].probs))],
        "truth": names[truth],
        "confidence": round(float(decisions[-1].confidence), 6),
    }


# ---------------------------------------------------------------------------- online
def online(ctx, clf, pols):
    a, rec = ctx.cfg.active, ctx.cfg.record
    names = clf.names
    cam = scene.camera_from(rec.camera)
    reach = {n: artifacts.reach(ctx.inputs["reachability"], n) for n in names}
    reach = {
        n: nbv.Candidates(g["R_w2c"][:], g["t_w2c"][:], g["elevation_deg"][:], g["azimuth_deg"][:]).subset(
            g["reachable"][:]
        )
        for n, g in reach.items()
    }
    rng = np.random.default_rng([ctx.cfg.seed, 7])
    budgets = list(range(a.max_moves + 1))
    runs = {**pols, "random": None, **({"detected": None} if a.online.detected else {})}
    stats = {n: {"correct": [], "conf": [], "moves": [], "length": [], "by_budget": []} for n in (*runs, "nomove")}
    fused_ok, reachable_ok, rows, shown = [], [], [], []
    bar = tqdm(total=a.online.trials, desc="active (online)", unit="trial", disable=not ctx.progress)
    for trial in range(a.online.trials):
        j = int(rng.integers(len(names)))
        yaw, offset = rng.uniform(0, 2 * np.pi), rng.uniform(-rec.offset_m, rec.offset_m, 2)
        seed = int(rng.integers(1 << 31))
        tab = scene.TableScene(
            _model(ctx, names[j]),
            cam,
            yaw,
            offset,
            seed,
            light_intensity=tuple(rec.light_intensity),
            ambient=tuple(rec.ambient),
            distractors=rec.distractors,
            table_texture=rec.table_texture,
        )
        # what takes the pictures: the rasteriser, or with record.renderer=mitsuba the path tracer of the same scene
        camera = tab
        if rec.renderer == "mitsuba":
            m = rec.mitsuba
            camera = pathtrace.PathTracedScene(
                tab, np.random.default_rng([seed, 2]), spp=m.spp, max_depth=m.max_depth, variant=m.variant
            )
        c = reach[names[j]]
        shift = np.array([offset[0], offset[1], 0.0])
        cands = nbv.Candidates(
            c.R_w2c, c.t_w2c - np.einsum("nij,j->ni", c.R_w2c, shift), c.elevation_deg, c.azimuth_deg
        )
        start = int(rng.integers(len(cands)))
        true_amb = nbv.expected_ambiguity(np.array([j]), tab.R_w2o[None], cands.centres, tab.center, clf.labels)
        reachable_ok.append(bool(true_amb.min() < a.threshold))
        seen: dict[int, dict] = {}

        def see(i, tab=tab, camera=camera, cands=cands, seed=seed, seen=seen):
            if i not in seen or clf.memory:  # with memory, observe depends on the views before
                shot = camera.capture(
                    cands.R_w2c[i],
                    cands.t_w2c[i],
                    np.random.default_rng([seed, i]),
                    rec.noise_std,
                    rec.blur_sigma,
                    masks=False,
                )
                seen[i] = clf.observe(shot["rgb"], cam.K, cands.R_w2c[i], cands.t_w2c[i], tab.center)
            return seen[i]

        def see_depth(
            i, camera=camera, cands=cands, seed=seed
        ):  # the same picture, the object found in its depth image
            shot = camera.capture(
                cands.R_w2c[i], cands.t_w2c[i], np.random.default_rng([seed, i]), rec.noise_std, rec.blur_sigma
            )
            return clf.observe(shot["rgb"], cam.K, cands.R_w2c[i], cands.t_w2c[i], None, depth=shot["depth"] / 1000.0)

        for name, pol in runs.items():
            pol = (
                policy.RandomPolicy(pols[a.policy], [seed, 1])
                if name == "random"
                else pols[a.policy]
                if name == "detected"
                else pol
            )
            try:
                path, dec = run_loop(
                    clf,
                    pol,
                    start,
                    see_depth if name == "detected" else see,
                    cands,
                    None if name == "detected" else tab.center,
                )
            except NoObjectFound:  # nothing found on the table: the trial fails
                path, dec = (
                    [start],
                    [
                        inference.Decision(
                            "classify", 1.0, np.full(len(names), 1.0 / len(names)), label="", confidence=0.0
                        )
                    ],
                )
                dec[0].probs[j] = 0.0
            pred = int(np.argmax(dec[-1].probs))
            length = (
                float(np.sum(np.linalg.norm(np.diff(cands.centres[path], axis=0), axis=1))) if len(path) > 1 else 0.0
            )
            st = stats[name]
            st["correct"].append(pred == j)
            st["conf"].append(float(dec[-1].probs[pred]))
            st["moves"].append(len(path) - 1)
            st["length"].append(length)
            st["by_budget"].append([b == j for b in answers_by_budget(dec, budgets)])
            if name == "paper":
                first = seen[start]["probs"]
                stats["nomove"]["correct"].append(int(np.argmax(first)) == j)
                stats["nomove"]["conf"].append(float(first.max()))
                fused_ok.append(int(np.argmax(policy.fused_evidence([seen[i] for i in path]))) == j)
            if name == a.policy and len(shown) < 4 and len(path) > 1:
                shown.append(
                    (
                        f"trial {trial} ({names[j]}, {name})",
                        [seen[i]["crop"] for i in path],
                        [
                            f"amb {seen[i]['ambiguity']:.2f} p {d.confidence:.2f} {d.label[:6]}"
                            for i, d in zip(path, dec)
                        ],
                    )
                )
            rows.append(
                {
                    "trial": trial,
                    "policy": name,
                    "object": names[j],
                    "yaw_deg": round(float(np.degrees(yaw)), 2),
                    "start": start,
                    "path": " ".join(map(str, path)),
                    "moves": len(path) - 1,
                    "path_length_m": round(length, 4),
                    "predicted": names[pred],
                    "correct": pred == j,
                    "confidence": round(float(dec[-1].probs[pred]), 6),
                    "ambiguities": " ".join(f"{d.ambiguity:.3f}" for d in dec),
                    "true_ambiguities": " ".join(f"{true_amb[i]:.3f}" for i in path),
                    "best_reachable_true_ambiguity": round(float(true_amb.min()), 6),
                }
            )
        camera.close()
        bar.update(1)
    bar.close()
    clf.policy = pols[a.policy]
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")  # noqa: E731
    per = {}
    for name, st in stats.items():
        curve = np.mean(st["by_budget"], 0).tolist() if st["by_budget"] else [mean(st["correct"])] * len(budgets)
        per[name] = {
            "online_accuracy": mean(st["correct"]),
            "mean_moves": mean(st["moves"]) if st["moves"] else 0.0,
            "mean_path_length_m": mean(st["length"]) if st["length"] else 0.0,
            **policy.calibration(st["conf"], st["correct"]),
            "accuracy_vs_moves": curve,
        }
    chosen = per[a.policy]
    ok = stats[a.policy]["correct"]
    return (
        {
            "n_trials": a.online.trials,
            "online_accuracy": chosen["online_accuracy"],
            "online_mean_moves": chosen["mean_moves"],
            "online_mean_path_length_m": chosen["mean_path_length_m"],
            "online_random_accuracy": per["random"]["online_accuracy"],
            "online_random_mean_moves": per["random"]["mean_moves"],
            "online_nomove_accuracy": per["nomove"]["online_accuracy"],
            "online_fused_accuracy": mean(fused_ok),
            "online_reachable_unambiguous": mean(reachable_ok),
            "online_accuracy_reachable": mean([o for o, r in zip(ok, reachable_ok) if r]),
            "online_detected_accuracy": per["detected"]["online_accuracy"] if "detected" in per else None,
            "policies": per,
        },
        rows,
        shown,
    )


_MODELS: dict = {}  # loaded once per process; two groups may both have an object called "strawberry"


def _model(ctx, name):
    key = (str(ctx.inputs["objects"]), str(ctx.inputs["cleanup"]), name, ctx.cfg.record.mesh)
    if key not in _MODELS:
        _MODELS[key] = scene.source_model(ctx.inputs["objects"], ctx.inputs["cleanup"], name, ctx.cfg.record.mesh)
    return _MODELS[key]
