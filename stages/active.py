"""Stage ``active``: active classification, evaluated offline on the recordings and online in
simulation, against a random next view and against not moving.

*Offline* (the paper's recorded test): in every ``test_active`` scene, from every reachable start
pose, moves go only to reachable recorded poses. Each recorded view is observed once (crop,
hypotheses, ambiguity, posteriors, next best view); runs are then replayed for every stop
threshold and every budget of 0..3 extra moves, with the next best view or a seeded random next
view (``active.offline.random_runs`` per start).

*Online*: ``active.online.trials`` trials with a random object, placement and reachable start
pose; at every step the scene is rendered from the current camera pose as in the recordings and
the full loop runs (:class:`aoc_core.inference.ActiveClassifier`), up to ``active.max_moves``
moves. The same trials are run with a random next view; "no move" is the first view's answer;
"fused" weighs the posteriors of all views visited by (1 - ambiguity). Each trial also logs the
true ambiguity of every view visited (its true object and placement, no estimate) and of the best
reachable candidate: ``online_reachable_unambiguous`` is the share of trials where some reachable
pose shows a view below the threshold at all, a ceiling on what any next-view policy can reach,
and ``online_accuracy_reachable`` the accuracy over those trials alone.

Writes ``metrics.json``, ``trials.csv`` (one row per online trial and policy), ``offline.png``
(success vs stop threshold for 0..3 extra moves) and ``trial.png`` (the views of a few trials).
"""

import csv
import json

import numpy as np
from tqdm import tqdm

from aoc_core import bop, inference, nbv, render, report, scene, store
from stages.record import camera_from, source_model

NAME = "active"
VERSION = 1
PARAMS = ["active", "record.camera", "record.noise_std", "record.blur_sigma", "record.light_intensity", "record.ambient",
          "record.table_texture", "record.mesh", "record.distractors", "record.offset_m", "seed"]


def make_classifier(ctx, fuse: bool = False) -> inference.ActiveClassifier:
    a = ctx.cfg.active
    return inference.ActiveClassifier.from_artifacts(ctx.inputs, threshold=a.threshold, top_k=a.top_k, aggregate=a.aggregate,
                                                     motion_cost=a.motion_cost, fuse=fuse, memory=a.memory)


def run(ctx) -> dict:
    render.choose_gl_platform(ctx.gl_platform)
    a = ctx.cfg.active
    clf = make_classifier(ctx)
    off = offline(ctx, clf)
    on, rows, shown = online(ctx, clf)
    k = list(a.offline.thresholds).index(a.threshold) if a.threshold in a.offline.thresholds else None
    metrics = {
        "threshold": a.threshold, "n_trials": len(rows) // 2,
        "offline_nbv_success": off["nbv"][k] if k is not None else None,
        "offline_random_success": off["random"][k] if k is not None else None,
        "offline_fused_success": off["nbv_fused"][k] if k is not None else None,
        "offline": off, **on,
    }
    store.write_json(ctx.out / "metrics.json", metrics)
    with open(ctx.out / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    offline_figure(off, a.threshold, ctx.out / "offline.png")
    if shown:
        report.contact_sheet([s[1] for s in shown], [s[0] for s in shown], [s[2] for s in shown], scale_to=96).save(ctx.out / "trial.png")
    return {k: metrics[k] for k in metrics if k != "offline"}


# ---------------------------------------------------------------------------- offline
def offline(ctx, clf) -> dict:
    a = ctx.cfg.active
    root = ctx.inputs["record"] / "bop"
    scenes = json.loads((root / "scenes.json").read_text())["active"]
    reach = store.open_zarr(ctx.inputs["reachability"] / "recorded.zarr")
    reach = {(int(s), int(i)): bool(r) for s, i, r in zip(reach["scene"][:], reach["im_id"][:], reach["reachable"][:])}
    thresholds, budgets = list(a.offline.thresholds), range(a.max_moves + 1)
    wins = {p: np.zeros((len(thresholds), len(budgets))) for p in ("nbv", "random", "nbv_fused")}
    n_runs = {"nbv": 0, "random": 0}
    rng = np.random.default_rng(ctx.cfg.seed)
    total = sum(len(s["images"]) for s in scenes.values())
    bar = tqdm(total=total, desc="active (offline)", unit="view", disable=not ctx.progress)
    for sid, info in scenes.items():
        sc = bop.BopScene(root / "test_active" / f"{int(sid):06d}")
        ids = [i for i in sc.im_ids if reach[(int(sid), i)]]
        bar.update(len(sc.im_ids) - len(ids))
        if len(ids) < 2:
            continue
        truth = clf.names.index(info["object"])
        cands = nbv.Candidates.from_scene(sc, ids)
        amb, probs, cost = np.zeros(len(ids)), np.zeros((len(ids), len(clf.names))), np.zeros((len(ids), len(ids)))
        for n, i in enumerate(ids):
            f = sc.frame(i)
            position = f.object_position()  # the object's known position
            clf.reset()  # offline paths are replayed from a table of single views: no memory across views
            obs = clf.observe(f.rgb, f.K, f.R_w2c, f.t_w2c, position)
            amb[n], probs[n] = obs["ambiguity"], obs["probs"]
            cost[n] = clf.expected(obs, cands, position) + a.motion_cost * np.linalg.norm(cands.centres - obs["centre"], axis=1)
            bar.update(1)
        logp = np.log(np.clip(probs, 1e-6, 1.0)) * (1.0 - amb)[:, None]
        for start in range(len(ids)):
            for ti, t in enumerate(thresholds):
                for b in budgets:
                    path = replay(start, amb, t, b, lambda p: best_unvisited(cost[p[-1]], p))
                    wins["nbv"][ti, b] += probs[path[-1]].argmax() == truth
                    wins["nbv_fused"][ti, b] += logp[path].sum(0).argmax() == truth
            n_runs["nbv"] += 1
            for _ in range(a.offline.random_runs):
                order = rng.permutation(len(ids))  # one random path per run, shared by all budgets
                for ti, t in enumerate(thresholds):
                    for b in budgets:
                        path = replay(start, amb, t, b, lambda p: next((int(i) for i in order if i not in p), None))
                        wins["random"][ti, b] += probs[path[-1]].argmax() == truth
                n_runs["random"] += 1
    bar.close()
    if not n_runs["nbv"]:
        raise ValueError("no recorded active scene has two or more reachable poses: check active.robot")
    return {"thresholds": thresholds, "extra_moves": list(budgets), "starts": n_runs["nbv"], "random_runs": n_runs["random"],
            "nbv": (wins["nbv"] / n_runs["nbv"]).tolist(), "nbv_fused": (wins["nbv_fused"] / n_runs["nbv"]).tolist(),
            "random": (wins["random"] / n_runs["random"]).tolist()}


def replay(start: int, amb: np.ndarray, threshold: float, budget: int, next_of) -> list[int]:
    """The views visited from ``start``: move while the view is ambiguous and moves are left;
    ``next_of(path)`` gives the next view, or None to stop."""
    path = [start]
    for _ in range(budget):
        if amb[path[-1]] < threshold:
            break
        n = next_of(path)
        if n is None:
            break
        path.append(n)
    return path


def best_unvisited(cost: np.ndarray, path: list[int]) -> int | None:
    """The next best view: None when the current pose is itself the best candidate, else the
    best candidate not visited yet (so the camera never oscillates between two views)."""
    if int(np.argmin(cost)) == path[-1]:
        return None
    masked = cost.copy()
    masked[path] = np.inf
    return int(np.argmin(masked)) if np.isfinite(masked).any() else None


# ---------------------------------------------------------------------------- online
def online(ctx, clf):
    a, rec = ctx.cfg.active, ctx.cfg.record
    names = clf.names
    cam = camera_from(rec.camera)
    reach = {n: store.open_zarr(ctx.inputs["reachability"] / n / "reach.zarr") for n in names}
    reach = {n: nbv.Candidates(g["R_w2c"][:], g["t_w2c"][:], g["elevation_deg"][:], g["azimuth_deg"][:]).subset(g["reachable"][:])
             for n, g in reach.items()}
    rng = np.random.default_rng([ctx.cfg.seed, 7])
    rows, shown = [], []
    acc = {p: [] for p in ("nbv", "random", "nomove", "fused")}
    moves, lengths, rmoves, reachable_ok = [], [], [], []
    bar = tqdm(total=a.online.trials, desc="active (online)", unit="trial", disable=not ctx.progress)
    for trial in range(a.online.trials):
        j = int(rng.integers(len(names)))
        yaw, offset = rng.uniform(0, 2 * np.pi), rng.uniform(-rec.offset_m, rec.offset_m, 2)
        seed = int(rng.integers(1 << 31))
        tab = scene.TableScene(_model(ctx, names[j]), cam, yaw, offset, seed, light_intensity=tuple(rec.light_intensity),
                               ambient=tuple(rec.ambient), distractors=rec.distractors, table_texture=rec.table_texture)
        c = reach[names[j]]
        shift = np.array([offset[0], offset[1], 0.0])
        cands = nbv.Candidates(c.R_w2c, c.t_w2c - np.einsum("nij,j->ni", c.R_w2c, shift), c.elevation_deg, c.azimuth_deg)
        start = int(rng.integers(len(cands)))
        true_amb = nbv.expected_ambiguity(np.array([j]), tab.R_w2o[None], cands.centres, tab.center, clf.labels)
        reachable_ok.append(bool(true_amb.min() < a.threshold))
        for policy in ("nbv", "random"):
            prng = np.random.default_rng([seed, 1 if policy == "random" else 0])
            path, decisions = [start], []
            fuse = np.zeros(len(names))
            clf.reset()
            while True:
                cur = path[-1]
                # the same pose gives the same picture under either policy (a static scene, seeded noise)
                shot = tab.capture(cands.R_w2c[cur], cands.t_w2c[cur], np.random.default_rng([seed, cur]), rec.noise_std,
                                   rec.blur_sigma, masks=False)
                obs = clf.observe(shot["rgb"], cam.K, cands.R_w2c[cur], cands.t_w2c[cur], tab.center)
                decisions.append(obs)
                fuse += (1.0 - obs["ambiguity"]) * np.log(np.clip(obs["probs"], 1e-6, 1.0))
                if obs["ambiguity"] < a.threshold or len(path) > a.max_moves:
                    break
                if policy == "nbv":
                    cost = clf.expected(obs, cands, tab.center) + a.motion_cost * np.linalg.norm(cands.centres - obs["centre"], axis=1)
                    n = best_unvisited(cost, path)
                else:
                    rest = [i for i in range(len(cands)) if i not in path]
                    n = int(prng.choice(rest)) if rest else None
                if n is None:
                    break
                path.append(n)
            pred = int(np.argmax(decisions[-1]["probs"]))
            length = float(np.sum(np.linalg.norm(np.diff(cands.centres[path], axis=0), axis=1))) if len(path) > 1 else 0.0
            acc[policy].append(pred == j)
            if policy == "nbv":
                acc["nomove"].append(int(np.argmax(decisions[0]["probs"])) == j)
                acc["fused"].append(int(np.argmax(fuse)) == j)
                moves.append(len(path) - 1)
                lengths.append(length)
                if len(shown) < 4 and len(path) > 1:
                    shown.append((f"trial {trial} ({names[j]})", [d["crop"] for d in decisions],
                                  [f"amb {d['ambiguity']:.2f} {names[int(np.argmax(d['probs']))][:6]}" for d in decisions]))
            else:
                rmoves.append(len(path) - 1)
            rows.append({"trial": trial, "policy": policy, "object": names[j], "yaw_deg": round(float(np.degrees(yaw)), 2),
                         "start": start, "path": " ".join(map(str, path)), "moves": len(path) - 1,
                         "path_length_m": round(length, 4), "predicted": names[pred], "correct": pred == j,
                         "ambiguities": " ".join(f"{d['ambiguity']:.3f}" for d in decisions),
                         "fused_predicted": names[int(np.argmax(fuse))],
                         "true_ambiguities": " ".join(f"{true_amb[i]:.3f}" for i in path),
                         "best_reachable_true_ambiguity": round(float(true_amb.min()), 6)})
        tab.close()
        bar.update(1)
    bar.close()
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")
    return ({"online_accuracy": mean(acc["nbv"]), "online_mean_moves": mean(moves), "online_mean_path_length_m": mean(lengths),
             "online_random_accuracy": mean(acc["random"]), "online_random_mean_moves": mean(rmoves),
             "online_nomove_accuracy": mean(acc["nomove"]), "online_fused_accuracy": mean(acc["fused"]),
             "online_reachable_unambiguous": mean(reachable_ok),
             "online_accuracy_reachable": mean([ok for ok, r in zip(acc["nbv"], reachable_ok) if r])}, rows, shown)


_MODELS: dict = {}


def _model(ctx, name):
    if name not in _MODELS:
        _MODELS[name] = source_model(ctx.inputs["objects"], ctx.inputs["cleanup"], name, ctx.cfg.record.mesh)
    return _MODELS[name]


def offline_figure(off, threshold, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    t = off["thresholds"]
    nbv_s, rnd = np.array(off["nbv"]), np.array(off["random"])
    for b in off["extra_moves"]:
        line, = ax.plot(t, nbv_s[:, b], "o-", label=f"NBV, {b} extra moves")
        ax.plot(t, rnd[:, b], "x--", color=line.get_color(), alpha=0.7, label=f"random, {b} extra moves")
    ax.axvline(threshold, color="grey", ls=":")
    ax.set_xlabel("stop threshold (ambiguity)")
    ax.set_ylabel("success rate on recorded scenes")
    ax.set_title("offline active vision")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
