"""How the belief plans its next view (``active.plan``): each way, replayed on the recordings.

For every group given, the recorded ``test_active`` scenes are observed once by the group's
:class:`~aoc_core.active.inference.ActiveClassifier` (the one ``make active`` evaluates), and the
offline loop (:func:`aoc_core.active.evaluation.run_loop`, from every start pose, moves only to the
scene's other poses) runs for the belief under every ``--plans`` variant. Prints, per group and
variant: the share right after 0 / 1 / 2 / 3 moves, the same right after one move over the starts
where some other pose truly shows the difference (true ambiguity below ``active.threshold``),
beside a random next view and the truly least ambiguous one, the share of that best view's gain
over random the choice captures, and the mean number of moves. The chosen views' figures equal
the active stage's ``offline.policies.belief`` for the same config. The random and truly best
next views are replayed once per group, with the belief's configured plan, to save time. A plan
also decides when the belief stops (a move must gain ``min_gain``), so under another plan the
stage's own random figures differ slightly (on foodboxes by at most 0.001).

Needs the groups' artifacts up to ``reachability`` (built if missing). Asserts nothing; the
online figures come from ``make active ARGS='active.plan=...'`` and ``make results``.
"""

import argparse
import time
from dataclasses import replace

import numpy as np

from aoc_core.active import evaluation, jobs, policy
from aoc_core.data import artifacts, store
from aoc_core.sim import render
from bench.common import ROOT, built, config, python_loop_s, record

ACTIVE_INPUTS = ("objects", "cleanup", "render", "encoder", "codebook", "rank", "classifier", "record", "reachability")


def parse(text: str) -> dict:
    """``"tempered:4"`` -> plan tempered, plan_temperature 4; ``"top_k"`` -> plan top_k;
    ``"posterior~0.7"`` -> plan posterior, the classifier trusted up to ambiguity 0.7 (``trusted_below``;
    by default ``split.threshold``, the ambiguity up to which it was trained)."""
    text, _, trusted = text.partition("~")
    plan, _, t = text.partition(":")
    return (
        {"plan": plan}
        | ({"plan_temperature": float(t)} if t else {})
        | ({"trusted_below": float(trusted)} if trusted else {})
    )


def observed(cfg, paths: dict) -> tuple:
    """The group's classifier, its belief policy, and its recorded scenes observed once."""
    spec = {
        "inputs": {k: str(paths[k]) for k in ACTIVE_INPUTS},
        "active": store.plain(cfg.active),
        "record": store.plain(cfg.record),
        "trusted_below": float(cfg.split.threshold),
        "seed": int(cfg.seed),
        "gl_platform": "auto",
    }
    clf, belief = jobs.classifier(spec), jobs.policies(spec)["belief"]
    r = artifacts.recorded_reach(paths["reachability"])
    reach = {(int(s), int(i)): bool(ok) for s, i, ok in zip(r["scene"][:], r["im_id"][:], r["reachable"][:])}
    root = artifacts.bop_root(paths["record"])
    scenes = artifacts.recorded_scenes(paths["record"])
    recs = [
        evaluation.observe_scene(clf, root, "test_active", int(s), info["object"], evaluation.reachable_ids(reach, s))
        for s, info in scenes.items()
    ]
    return spec, clf, belief, [r for r in recs if r is not None]


def replay(clf, recs, pols: dict, budgets: list, threshold: float) -> dict:
    """Right answers by budget over every start, and over the starts where another pose shows the
    difference, for each of ``pols`` (``make(rec, start)`` -> a policy); and the mean moves."""
    out = {n: {"all": np.zeros(len(budgets)), "shows": np.zeros(len(budgets)), "moves": []} for n in pols}
    n = n_shows = 0
    for rec in recs:
        see = rec.views.__getitem__
        for start in range(len(rec.im_ids)):
            shows = bool(np.delete(rec.true_ambiguity, start).min() < threshold)
            n, n_shows = n + 1, n_shows + shows
            for name, make in pols.items():
                for pol, weight in make(rec, start):
                    path, dec = evaluation.run_loop(clf, pol, start, see, rec.candidates, rec.position)
                    ok = np.array(evaluation.answers_by_budget(dec, budgets)) == rec.truth
                    out[name]["all"] += weight * ok
                    out[name]["shows"] += weight * ok * shows
                    out[name]["moves"].append(len(path) - 1)
    return {k: {"all": v["all"] / n, "shows": v["shows"] / max(n_shows, 1), "moves": float(np.mean(v["moves"]))}
            for k, v in out.items()} | {"_starts": (n, n_shows)}  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", default="foodboxes,bottles")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    ap.add_argument(
        "--plans",
        default="posterior,tempered:2,tempered:4,tempered:8,mixture,top_k",
        help="plan[:plan_temperature][~trusted_below], comma-separated",
    )
    ap.add_argument("overrides", nargs="*", help="Hydra overrides")
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    plans = args.plans.split(",")
    print(f"machine speed: a pure-Python loop of 10^7 additions took {python_loop_s():.2f} s")
    figures = {}
    for group in args.groups.split(","):
        cfg = config(f"group={group}", f"preset={args.preset}", f"artifacts_dir={args.artifacts}", *args.overrides)
        out = built(cfg, "reachability", "classifier")
        t0 = time.perf_counter()
        spec, clf, belief, recs = observed(cfg, {k: out[k] for k in ACTIVE_INPUTS})
        a, seed = spec["active"], spec["seed"]
        budgets, runs = list(range(a["max_moves"] + 1)), a["offline"]["random_runs"]

        def random_views(rec, start, runs=runs, belief=belief, seed=seed):
            return [(policy.RandomPolicy(belief, [seed, rec.scene_id, start, r]), 1 / runs) for r in range(runs)]

        def best_views(rec, start, belief=belief):
            return [(policy.GivenNextView(belief, np.argsort(rec.true_ambiguity, kind="stable")), 1)]

        base = replay(clf, recs, {"random": random_views, "best": best_views}, budgets, a["threshold"])
        variants = {p: replace(belief, **parse(p)) for p in plans}
        chosen_views = {p: (lambda rec, start, pol=pol: [(pol, 1)]) for p, pol in variants.items()}
        rows = replay(clf, recs, chosen_views, budgets, a["threshold"])
        n, n_shows = rows["_starts"]
        rnd, best = base["random"]["shows"][1], base["best"]["shows"][1]
        print(f"\n{group}: {len(recs)} recorded scenes, {n} starts, {n_shows} where another pose shows the difference "
              f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip
        print(f"{'plan':<14}{'0 / 1 / 2 / 3 moves':>28}{'1 move where shown: chosen / random / best':>46}"
              f"{'share of best':>15}{'moves':>7}")  # fmt: skip
        for p in plans:
            r = rows[p]
            chosen = r["shows"][1]
            share = (chosen - rnd) / (best - rnd) if best > rnd else float("nan")
            print(f"{p:<14}{' / '.join(f'{x:.3f}' for x in r['all']):>28}"
                  f"{f'{chosen:.3f} / {rnd:.3f} / {best:.3f}':>46}{share:>15.3f}{r['moves']:>7.3f}")  # fmt: skip
            figures[f"{group}_{p}"] = {
                "offline": [round(float(x), 4) for x in r["all"]],
                "shown_1_move": [round(float(x), 4) for x in (chosen, rnd, best)],
                "share_of_best": round(float(share), 4),
                "mean_moves": round(r["moves"], 3),
            }
    print(f"\nmachine speed: a pure-Python loop of 10^7 additions took {python_loop_s():.2f} s")
    record({"plan": figures})


if __name__ == "__main__":
    main()
