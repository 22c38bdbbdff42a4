"""How well active classification does: the offline replay of recorded scenes and the online
trials in simulation, as functions over observations and a render callback.

Every decision comes from :meth:`aoc_core.active.inference.ActiveClassifier.decide`, the second half of
the ``step`` a robot calls (:func:`run_loop`: observe the current pose, let the policy decide,
move where it says, until it classifies).

*Offline* (:func:`offline`, the paper's recorded test): in every recorded scene, from every start
pose, moves go only to the scene's other poses; each recorded view is observed once and the loop
runs from every start for every stop threshold of the paper policy, for every other policy, for a
seeded random next view with either's stop rule, and with the truly least ambiguous unvisited
pose next (``best_view``: what a next-view choice by ambiguity reaches with that policy's evidence
and stop rule if it knew the truth). Each also over the starts from which some other pose is truly
below the threshold (``*_reachable``). A run of ``max_moves`` also gives every smaller budget:
the answer after ``b`` moves is the one the loop held there.

*Online* (:func:`online`): trials of a random object, placement and start pose; every view is
pictured by the trial's ``capture`` callback (the recording scene, :mod:`aoc_core.sim.recording`),
the same picture for the same pose under every policy. "no move" is the first view's classifier
answer, "fused" the paper path's posteriors weighted by (1 - ambiguity), "best" the chosen policy
with the truly least ambiguous unvisited candidate next (what its next views reach at most, with
its evidence and stop rule). Each trial also logs the
true ambiguity of every view visited and of the best candidate: ``online_reachable_unambiguous``
is the share of trials where some pose shows a view below the threshold at all, a ceiling on what
any next-view policy can reach.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from aoc_core.active import inference, nbv, policy
from aoc_core.data import bop
from aoc_core.perception import ambiguity
from aoc_core.perception.detection import NoObjectFound
from aoc_core.sim import recording, scene


def run_loop(clf, pol, start: int, see, candidates: nbv.Candidates, target: np.ndarray | None):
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


# ---------------------------------------------------------------------------- offline
@dataclass
class Recorded:
    """One recorded scene, observed: its poses, the true object, and per pose what ``observe``
    said and the true ambiguity of the view (the recording's true object and pose decide)."""

    scene_id: int
    im_ids: list[int]
    truth: int
    views: list[dict]
    true_ambiguity: np.ndarray
    candidates: nbv.Candidates
    position: np.ndarray  # the object's known position (it does not move)


def observe_recorded(clf, root, scenes: dict, reachable: dict, split: str = "test_active", bar=None):
    """The :class:`Recorded` scenes of a BOP dataset ``root`` (``scenes``: its index), each with
    its reachable poses (``reachable[(scene, im_id)]``); scenes with fewer than two are left out."""
    for sid, info in scenes.items():
        rec = observe_scene(clf, root, split, int(sid), info["object"], reachable_ids(reachable, sid), bar)
        if rec is not None:
            yield rec


def reachable_ids(reachable: dict, sid) -> set[int]:
    """The im_ids of scene ``sid`` that ``reachable[(scene, im_id)]`` marks reachable."""
    return {i for (s, i), yes in reachable.items() if s == int(sid) and yes}


def observe_scene(clf, root, split: str, sid: int, obj: str, reachable: set, bar=None) -> Recorded | None:
    """Recorded scene ``sid`` of object ``obj``, observed at its ``reachable`` im_ids (None: fewer than two)."""
    sc = bop.BopScene(bop.scene_folder(root, split, sid))
    ids = [i for i in sc.im_ids if i in reachable]
    if bar is not None:
        bar.update(len(sc.im_ids) - len(ids))
    if len(ids) < 2:
        return None
    truth = clf.names.index(obj)
    position = sc.frame(ids[0]).object_position()
    views, true_amb = [], []
    for i in ids:
        f = sc.frame(i)
        clf.reset()
        views.append(clf.observe(f.rgb, f.K, f.R_w2c, f.t_w2c, position))
        true_view = bop.view_direction(f.gt[0].R_m2c, f.gt[0].t_m2c)
        true_amb.append(ambiguity.view_ambiguity(*clf.labels[truth], true_view))
        if bar is not None:
            bar.update(1)
    return Recorded(sid, ids, truth, views, np.array(true_amb), nbv.Candidates.from_scene(sc, ids), position)


def offline(
    clf, pols: dict, scenes: Iterable[Recorded], threshold: float, thresholds, max_moves: int, random_runs: int, seed
) -> tuple[dict, list[dict]]:
    """Success rates of every policy over the recorded ``scenes`` (see the module's text), and one
    row per start and policy (path and answer). ``pols`` holds ``paper`` and the other policies."""
    args = threshold, thresholds, max_moves, random_runs, seed
    return offline_summary([offline_scene(clf, pols, rec, *args) for rec in scenes], thresholds, random_runs)


def offline_scene(
    clf, pols: dict, rec: Recorded, threshold: float, thresholds, max_moves: int, random_runs: int, seed
) -> dict:
    """The counts of one recorded scene (:func:`offline_summary` adds them up): every start of it
    under every policy, threshold and random run. It depends on the scene alone, so the scenes
    may be counted in any number of processes."""
    thresholds, budgets = list(thresholds), list(range(max_moves + 1))
    memo: dict = {}  # the paper policy's expected ambiguities of this scene's views, for every threshold
    paper_t = {t: policy.with_limits(pols["paper"], threshold=t, _memo=memo) for t in thresholds}
    wins = {
        "paper": np.zeros((len(thresholds), len(budgets))),
        "paper_random": np.zeros((len(thresholds), len(budgets))),
        "paper_fused": np.zeros(len(thresholds)),
    }
    kinds = ("nbv", "random", "best_view")
    per = {n: {k + part: np.zeros(len(budgets)) for k in kinds for part in ("", "_reachable")} for n in pols}
    n_starts, n_random, n_reach, rows = 0, 0, 0, []
    others = [n for n in pols if n != "paper"]
    truth, views, cands, position = rec.truth, rec.views, rec.candidates, rec.position
    see = views.__getitem__
    best_first = np.argsort(rec.true_ambiguity, kind="stable")  # the reference's next views
    for start in range(len(rec.im_ids)):
        n_starts += 1
        shows = bool(np.delete(rec.true_ambiguity, start).min() < threshold)  # another pose shows the difference
        n_reach += shows

        def right(dec, truth=truth):
            return np.array(answers_by_budget(dec, budgets)) == truth

        def count(name, kind, ok, shows=shows):
            per[name][kind] += ok
            per[name][kind + "_reachable"] += ok * shows

        def row(name, path, dec, start=start):
            rows.append(_offline_row(rec, start, name, path, dec, clf.names))

        for name in pols:
            given = policy.GivenNextView(pols[name], best_first)
            count(name, "best_view", right(run_loop(clf, given, start, see, cands, position)[1]))
        for ti, t in enumerate(thresholds):
            path, dec = run_loop(clf, paper_t[t], start, see, cands, position)
            ok = right(dec)
            wins["paper"][ti] += ok
            wins["paper_fused"][ti] += int(np.argmax(policy.fused_evidence([views[v] for v in path]))) == truth
            if t == threshold:
                count("paper", "nbv", ok)
                row("paper", path, dec)
        for name in others:
            path, dec = run_loop(clf, pols[name], start, see, cands, position)
            count(name, "nbv", right(dec))
            row(name, path, dec)
        for r in range(random_runs):
            run_seed = [seed, rec.scene_id, start, r]
            n_random += 1
            for ti, t in enumerate(thresholds):
                _, dec = run_loop(clf, policy.RandomPolicy(paper_t[t], run_seed), start, see, cands, position)
                ok = right(dec)
                wins["paper_random"][ti] += ok
                if t == threshold:
                    count("paper", "random", ok)
            for name in others:
                _, dec = run_loop(clf, policy.RandomPolicy(pols[name], run_seed), start, see, cands, position)
                count(name, "random", right(dec))
    return {"wins": wins, "per": per, "starts": n_starts, "random_runs": n_random, "reach": n_reach, "rows": rows}


def offline_summary(tallies: list[dict], thresholds, random_runs: int) -> tuple[dict, list[dict]]:
    """The success rates of :func:`offline` from the counts of its scenes, in scene order."""
    if not tallies:
        raise ValueError("no recorded active scene has two or more reachable poses: check active.robot")
    wins = {k: sum(t["wins"][k] for t in tallies) for k in tallies[0]["wins"]}
    per = {n: {k: sum(t["per"][n][k] for t in tallies) for k in v} for n, v in tallies[0]["per"].items()}
    n_starts, n_random, n_reach = (sum(t[k] for t in tallies) for k in ("starts", "random_runs", "reach"))
    summary = {
        "thresholds": list(thresholds),
        "extra_moves": list(range(wins["paper"].shape[1])),
        "starts": n_starts,
        "random_runs": n_random,
        "nbv": (wins["paper"] / n_starts).tolist(),
        "random": (wins["paper_random"] / max(n_random, 1)).tolist(),
        "paper_fused": (wins["paper_fused"] / n_starts).tolist(),
        "starts_reachable": n_reach,
        "policies": {n: _rates(v, n_starts, n_reach, random_runs) for n, v in per.items()},
    }
    return summary, [r for t in tallies for r in t["rows"]]


def _rates(v: dict, n_starts: int, n_reach: int, runs: int) -> dict:
    """Counts of right answers by budget -> success rates: over every start (``runs`` random runs
    each) or, for ``*_reachable``, over the starts from which some other pose is truly below the threshold."""
    return {
        k: (
            c / max((n_reach if k.endswith("_reachable") else n_starts) * (runs if k.startswith("random") else 1), 1)
        ).tolist()
        for k, c in v.items()
    }


def _offline_row(rec: Recorded, start, name, path, decisions, names) -> dict:
    ids = rec.im_ids
    return {
        "scene": rec.scene_id,
        "start_im_id": ids[start],
        "policy": name,
        "path_im_ids": " ".join(str(ids[i]) for i in path),
        "moves": len(path) - 1,
        "predicted": names[int(np.argmax(decisions[-1].probs))],
        "truth": names[rec.truth],
        "confidence": round(float(decisions[-1].confidence), 6),
    }


# ---------------------------------------------------------------------------- online
@dataclass
class Trial:
    """One online trial: object ``truth`` placed at ``yaw``, the candidate poses (the first view at
    ``start``), the true ambiguity of every candidate's view, and ``capture(i, depth)``: the picture
    (and with ``depth`` the depth image) at candidate ``i``; a pose pictured again is not rendered
    again."""

    index: int
    truth: int
    yaw: float
    start: int
    candidates: nbv.Candidates
    true_ambiguity: np.ndarray
    centre: np.ndarray  # the object's position
    K: np.ndarray
    seed: int  # the trial's own: its pictures' noise, its random next views
    capture: Callable[[int, bool], dict]
    close: Callable[[], None]


def simulated_trials(
    n: int,
    names: list,
    labels: list,
    model: Callable,
    reach: dict,
    cam: scene.CameraModel,
    rec,
    seed: int,
    indices: Iterable[int] | None = None,
) -> Iterator[Trial]:
    """``n`` seeded trials on the recording scene of the ``record`` config ``rec``: a random object,
    yaw, offset and start among its reachable candidates ``reach[name]`` (a :class:`Candidates`
    around the origin, moved with the object); ``model(name)`` is the mesh pictured by ``cam``.
    ``indices``: only these of the ``n`` trials, each the same as in the whole sequence."""
    rng = np.random.default_rng([seed, 7])
    wanted = set(range(n) if indices is None else indices)
    for trial in range(n):
        j = int(rng.integers(len(names)))
        yaw, offset = rng.uniform(0, 2 * np.pi), rng.uniform(-rec["offset_m"], rec["offset_m"], 2)
        trial_seed = int(rng.integers(1 << 31))
        c = reach[names[j]]
        start = int(rng.integers(len(c.R_w2c)))
        if trial not in wanted:  # its draws are made all the same: every trial is the one of the whole sequence
            continue
        tab = recording.table_scene(model(names[j]), cam, yaw, offset, trial_seed, rec)
        camera = recording.recording_camera(tab, rec, np.random.default_rng([trial_seed, 2]))
        shift = np.array([offset[0], offset[1], 0.0])
        t_w2c = c.t_w2c - np.einsum("nij,j->ni", c.R_w2c, shift)
        cands = nbv.Candidates(c.R_w2c, t_w2c, c.elevation_deg, c.azimuth_deg)
        true_amb = nbv.expected_ambiguity(np.array([j]), tab.R_w2o[None], cands.centres, tab.center, labels)

        def capture(i, depth, camera=camera, cands=cands, trial_seed=trial_seed):
            noise = rec["noise_std"], rec["blur_sigma"]
            rng = np.random.default_rng([trial_seed, i])
            return camera.capture(cands.R_w2c[i], cands.t_w2c[i], rng, *noise, masks=False, depth=depth)

        yield Trial(trial, j, yaw, start, cands, true_amb, tab.center, cam.K, trial_seed, capture, camera.close)


def _failed(names, truth) -> list:
    """The decisions of a trial where nothing was found on the table: a uniform answer, not the truth."""
    probs = np.full(len(names), 1.0 / len(names))
    probs[truth] = 0.0
    return [inference.Decision("classify", 1.0, probs, label="", confidence=0.0)]


def online(
    clf,
    pols: dict,
    trials: Iterable[Trial],
    chosen: str,
    threshold: float,
    max_moves: int,
    detected: bool,
    on_trial=None,
) -> tuple[dict, list[dict], list]:
    """Every policy of ``pols``, a random next view with ``chosen``'s stop rule and (``detected``)
    ``chosen`` with the object's position found in each view's depth image, on every trial.
    Returns the summary, one row per trial and policy, and a few trials of ``chosen`` to show."""
    results = []
    for t in trials:
        results.append(online_trial(clf, pols, t, chosen, threshold, max_moves, detected))
        if on_trial is not None:
            on_trial()
    clf.policy = pols[chosen]
    return online_summary(results, list(pols), chosen, max_moves, detected)


def runs_of(pols, detected: bool) -> list[str]:
    """What runs on every trial: the policies, a random and the truly best next view (the chosen
    policy's evidence and stop rule) and, with ``detected``, the chosen policy with the object
    found in depth."""
    return [*pols, "random", "best", *(["detected"] if detected else [])]


def online_trial(clf, pols: dict, t: Trial, chosen: str, threshold: float, max_moves: int, detected: bool) -> dict:
    """One trial under every run of :func:`runs_of` (:func:`online_summary` adds the trials up). It
    depends on the trial alone, so the trials may run in any number of processes."""
    names, budgets = clf.names, list(range(max_moves + 1))
    j, cands, true_amb = t.truth, t.candidates, t.true_ambiguity
    out = {"stats": {}, "fused_ok": None, "reachable_ok": bool(true_amb.min() < threshold), "rows": [], "shown": None}
    seen: dict[int, dict] = {}

    def see(i):
        if i not in seen or clf.memory:  # with memory, observe depends on the views before
            rgb = t.capture(i, False)["rgb"]
            seen[i] = clf.observe(rgb, t.K, t.candidates.R_w2c[i], t.candidates.t_w2c[i], t.centre)
        return seen[i]

    def see_depth(i):  # the same picture, the object found in its depth image
        shot = t.capture(i, True)
        c = t.candidates
        return clf.observe(shot["rgb"], t.K, c.R_w2c[i], c.t_w2c[i], None, depth=shot["depth"] / 1000.0)

    runs = pols | {
        "random": policy.RandomPolicy(pols[chosen], [t.seed, 1]),
        "best": policy.GivenNextView(pols[chosen], np.argsort(true_amb, kind="stable")),
        "detected": pols[chosen],
    }
    for name in runs_of(pols, detected):
        pol = runs[name]
        try:
            path, dec = run_loop(
                clf, pol, t.start, see_depth if name == "detected" else see, cands,
                None if name == "detected" else t.centre,
            )  # fmt: skip
        except NoObjectFound:  # nothing found on the table: the trial fails
            path, dec = [t.start], _failed(names, j)
        pred = int(np.argmax(dec[-1].probs))
        out["stats"][name] = {
            "correct": pred == j,
            "conf": float(dec[-1].probs[pred]),
            "moves": len(path) - 1,
            "length": float(np.sum(np.linalg.norm(np.diff(cands.centres[path], axis=0), axis=1))),
            "by_budget": [b == j for b in answers_by_budget(dec, budgets)],
        }
        if name == "paper":
            first = seen[t.start]["probs"]
            out["stats"]["nomove"] = {"correct": int(np.argmax(first)) == j, "conf": float(first.max())}
            out["fused_ok"] = int(np.argmax(policy.fused_evidence([seen[i] for i in path]))) == j
        if name == chosen and len(path) > 1:
            out["shown"] = (
                f"trial {t.index} ({names[j]}, {name})",
                [seen[i]["crop"] for i in path],
                [f"amb {seen[i]['ambiguity']:.2f} p {d.confidence:.2f} {d.label[:6]}" for i, d in zip(path, dec)],
            )
        out["rows"].append(_online_row(t, name, path, dec, names, pred, out["stats"][name]["length"]))
    t.close()
    return out


def online_summary(results: list[dict], pols, chosen: str, max_moves: int, detected: bool):
    """:func:`online`'s summary, rows and trials to show from its trials' results, in trial order."""
    budgets = list(range(max_moves + 1))
    keys = ("correct", "conf", "moves", "length", "by_budget")
    stats = {n: {k: [] for k in keys} for n in (*runs_of(pols, detected), "nomove")}
    for r in results:
        for name, st in r["stats"].items():
            for k, v in st.items():
                stats[name][k].append(v)
    fused_ok = [r["fused_ok"] for r in results if r["fused_ok"] is not None]
    shown = [r["shown"] for r in results if r["shown"] is not None][:4]
    rows = [row for r in results for row in r["rows"]]
    summary = _online_summary(stats, fused_ok, [r["reachable_ok"] for r in results], chosen, budgets, len(results))
    return summary, rows, shown


def _online_row(t: Trial, name, path, dec, names, pred, length) -> dict:
    return {
        "trial": t.index,
        "policy": name,
        "object": names[t.truth],
        "yaw_deg": round(float(np.degrees(t.yaw)), 2),
        "start": t.start,
        "path": " ".join(map(str, path)),
        "moves": len(path) - 1,
        "path_length_m": round(length, 4),
        "predicted": names[pred],
        "correct": pred == t.truth,
        "confidence": round(float(dec[-1].probs[pred]), 6),
        "ambiguities": " ".join(f"{d.ambiguity:.3f}" for d in dec),
        "true_ambiguities": " ".join(f"{t.true_ambiguity[i]:.3f}" for i in path),
        "best_reachable_true_ambiguity": round(float(t.true_ambiguity.min()), 6),
    }


def _mean(x) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def _online_summary(stats, fused_ok, reachable_ok, chosen, budgets, n_trials) -> dict:
    per = {}
    for name, st in stats.items():
        curve = np.mean(st["by_budget"], 0).tolist() if st["by_budget"] else [_mean(st["correct"])] * len(budgets)
        per[name] = {
            "online_accuracy": _mean(st["correct"]),
            "mean_moves": _mean(st["moves"]) if st["moves"] else 0.0,
            "mean_path_length_m": _mean(st["length"]) if st["length"] else 0.0,
            **policy.calibration(st["conf"], st["correct"]),
            "accuracy_vs_moves": curve,
        }
    top = per[chosen]
    ok = stats[chosen]["correct"]
    return {
        "n_trials": n_trials,
        "online_accuracy": top["online_accuracy"],
        "online_mean_moves": top["mean_moves"],
        "online_mean_path_length_m": top["mean_path_length_m"],
        "online_random_accuracy": per["random"]["online_accuracy"],
        "online_random_mean_moves": per["random"]["mean_moves"],
        "online_best_accuracy": per["best"]["online_accuracy"],
        "online_nomove_accuracy": per["nomove"]["online_accuracy"],
        "online_fused_accuracy": _mean(fused_ok),
        "online_reachable_unambiguous": _mean(reachable_ok),
        "online_accuracy_reachable": _mean([o for o, r in zip(ok, reachable_ok) if r]),
        "online_detected_accuracy": per["detected"]["online_accuracy"] if "detected" in per else None,
        "policies": per,
    }
