"""Ambiguity of views: how well the best view of another object imitates a view of this one.

ambiguity(R_i, A) = max over the other objects B and their rotations R of
cossim(enc(view_A(R_i)), enc(view_B(R))) (paper, Eq. 3). The max over R starts at B's codebook
best match(es) and refines it by a *descent search* over Euler-angle offsets applied in the camera
frame: at step s every combination of ``points`` offsets per axis in [-d_s, d_s],
d_s = radius / shrink**s, is rendered and encoded (except the zero offset, the current pose, whose
similarity is known), and the best candidate becomes the new centre if it is better.
The search only moves to a better candidate, so it never lowers the similarity of its start.

Beyond the paper, ``Schedule.same_pose`` also renders B at the label view's own rotation R_i (one
render) and lets it compete with the codebook matches for the start: when the objects' meshes share
a frame (variants of one product, as in the example groups) a view that shows no difference then
reaches its true maximum (B at R_i looks the same), which a search from a codebook entry up to half a
grid step away often misses; when they do not, that start is simply worse than the codebook's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def view_ambiguity(directions: np.ndarray, values: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The ambiguity of the label view nearest to each unit direction ``d (..., 3)`` of one object:
    ``values (L,)`` of its label views along ``directions (L, 3)`` (the rank stage's)."""
    return values[np.argmax(d @ directions.T, axis=-1)]


@dataclass(frozen=True)
class Schedule:
    steps: int = 5
    points: int = 6  # offsets per axis and step
    radius: float = 0.4  # radians, half-width of the first step's grid
    shrink: float = 1.5
    starts: int = 1  # codebook best matches to start from
    early_stop: float = 0.0  # stop a start when a step improves the similarity by less than this
    same_pose: bool = False  # let B at the label view's own rotation compete for the start (one render)

    def offsets(self, step: int) -> np.ndarray:
        """Euler offsets of one step: ``points**3`` combinations, less the zero offset (the current
        pose) when ``points`` is odd."""
        d = self.radius / self.shrink**step
        axis = np.linspace(-d, d, self.points)
        if self.points % 2:
            axis[self.points // 2] = 0.0  # exactly, whatever linspace's rounding
        grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
        return grid[np.any(grid != 0.0, axis=1)]

    @property
    def renders_per_step(self) -> int:
        return self.points**3 - self.points % 2

    @property
    def max_renders(self) -> int:
        return self.starts * self.steps * self.renders_per_step + int(self.same_pose)


REFERENCE_SCHEDULE = Schedule(steps=5, points=6, radius=0.4, shrink=1.5, starts=1)


def schedule_from(c) -> Schedule:
    """The descent search's schedule from the ``rank`` config."""
    return Schedule(
        steps=c.steps,
        points=c.points,
        radius=c.radius,
        shrink=c.shrink,
        starts=c.starts,
        early_stop=c.early_stop,
        same_pose=bool(c.same_pose_start),
    )


def perturb(R: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``E(offset) @ R`` for every offset: rotations ``(M, 3, 3)`` around ``R (3, 3)`` in camera axes."""
    return Rotation.from_euler("xyz", offsets).as_matrix() @ R


def descent_search(z_query: np.ndarray, starts_R: np.ndarray, starts_sim: np.ndarray, embed_views, schedule: Schedule):
    """Maximise the similarity to ``z_query (D,)`` over rotations of the other object.

    ``embed_views(R (M, 3, 3)) -> (M, D)`` renders and encodes the other object. Returns the best
    similarity, its rotation, the number of renders used and the best similarity after each step
    ``(steps + 1,)`` (entry 0: the codebook start).
    """
    best_sim, best_R = float(starts_sim[0]), starts_R[0]
    history = np.full(schedule.steps + 1, best_sim)
    renders = 0
    for R0, s0 in zip(starts_R[: schedule.starts], starts_sim[: schedule.starts]):
        cur_R, cur_sim = R0, float(s0)
        for step in range(schedule.steps):
            cand = perturb(cur_R, schedule.offsets(step))
            sims = embed_views(cand) @ z_query
            renders += len(cand)
            j = int(np.argmax(sims))
            gain = float(sims[j]) - cur_sim
            if gain > 0:
                cur_sim, cur_R = float(sims[j]), cand[j]
            if cur_sim > best_sim:
                best_sim, best_R = cur_sim, cur_R
            history[step + 1] = max(history[step + 1], best_sim)
            if schedule.early_stop and gain < schedule.early_stop:
                break  # later steps keep this start's best (the running max below)
    return best_sim, best_R, renders, np.maximum.accumulate(history)


def normalize(
    sim: np.ndarray, method: str = "linear", directions: np.ndarray | None = None, smooth_k: int = 0
) -> np.ndarray:
    """Map raw similarities ``(N,)`` of one object's label views to ambiguity in [0, 1].

    ``linear`` (the paper's text): (s - min) / (max - min). ``rank`` (the reference code): the rank
    percentile, after an optional median over each view's ``smooth_k`` nearest views (needs
    ``directions (N, 3)``).
    """
    s = np.asarray(sim, np.float64)
    if smooth_k and smooth_k > 1:
        if directions is None:
            raise ValueError("smoothing needs the view directions")
        near = np.argsort(-(directions @ directions.T), axis=1)[:, :smooth_k]
        s = np.median(s[near], axis=1)
    if method == "linear":
        span = s.max() - s.min()
        return (s - s.min()) / span if span > 0 else np.ones_like(s)
    if method == "rank":
        from scipy.stats import rankdata

        return (rankdata(s) - 1) / max(len(s) - 1, 1)
    raise ValueError(f"unknown normalisation {method!r}; use 'linear' or 'rank'")


# below this spread of the raw similarity over every view, no view tells an object from its best
# imitation: real look-alikes spread by 0.18 to 0.21 at the tiny preset, two copies of one mesh by 2e-7
SPREAD_FLOOR = 1e-3


def look_alike(names: list[str], raw: dict[str, np.ndarray], matched: dict[str, np.ndarray]) -> list[str]:
    """The objects of ``raw`` (their raw similarity; ``matched``: the index in ``names`` of the
    object that imitates each view best) that some other object imitates from every view alike, each with the object
    that does: ``"a and b (spread 1.8e-07)"``. Min-max normalising their similarity would only
    stretch rounding noise into ambiguities from 0 to 1."""
    out = []
    for a in raw:
        spread = float(np.ptp(raw[a]))
        if spread < SPREAD_FLOOR:
            other = names[int(np.bincount(matched[a]).argmax())]
            out.append(f"{a} and {other} (spread {spread:.2g})")
    return out


def ground_truth_metrics(ambiguity: np.ndarray, diff_fraction: np.ndarray) -> dict:
    """How the ranking agrees with the difference masks: Spearman(ambiguity, -diff_fraction) and the
    mean ambiguity of views that show no difference and of views where > 20% of the object differs."""
    from scipy.stats import spearmanr

    nondisc, disc = diff_fraction == 0, diff_fraction > 0.2
    rho = spearmanr(ambiguity, -diff_fraction).statistic if np.ptp(diff_fraction) > 0 else float("nan")
    return {
        "spearman_gt": float(rho),
        "mean_ambiguity_nondiscriminative": float(ambiguity[nondisc].mean()) if nondisc.any() else float("nan"),
        "mean_ambiguity_discriminative": float(ambiguity[disc].mean()) if disc.any() else float("nan"),
        "n_nondiscriminative": int(nondisc.sum()),
        "n_discriminative": int(disc.sum()),
    }


# ------------------------------------------------------------------------ sharded search work
_CACHE: dict = {}


def _cached(key, make):
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def search_range(job: dict) -> dict:
    """Descent search of label-view embeddings ``job['z'] (M, D)`` against one other object.

    ``job``: ``mesh`` (the other object's mesh), ``settings`` (RenderSettings), ``encoder`` (the
    encoder stage's folder; the other object's views are its templates), ``codebook`` (its
    codebook.zarr), ``schedule``, ``start``, and with ``schedule.same_pose`` the label views'
    rotations ``R (M, 3, 3)``. Each view depends only on its
    own inputs, so any split into jobs gives the same arrays.
    """
    import torch

    from aoc_core.data import store
    from aoc_core.perception import encoders
    from aoc_core.perception.codebook import Codebook
    from aoc_core.sim import render

    torch.set_num_threads(1)  # the same arithmetic in every process, so any split gives the same bits
    encoder = encoders.cached(job["encoder"])
    book = _cached(
        ("book", str(job["codebook"])),
        lambda: (lambda g: Codebook(g["embeddings"][:], g["R"][:]))(store.open_zarr(job["codebook"])),
    )
    renderer = render.cached_renderer(job["mesh"], None, job["settings"])

    def embed(Rc):
        views = [renderer.render(r) for r in Rc]
        return encoder.encode(np.stack([v.rgb for v in views]), np.stack([v.mask for v in views]), batch=len(Rc))

    schedule: Schedule = job["schedule"]
    z = job["z"]
    starts_R, starts_sim, _ = book.topk(z, schedule.starts)
    if schedule.same_pose:  # B at A's own rotation joins the candidates; the best `starts` of them are searched
        R_same = np.asarray(job["R"], starts_R.dtype)
        sim_same = np.sum(embed(R_same) * z, axis=1)
        cand_R = np.concatenate([starts_R, R_same[:, None]], axis=1)
        cand_sim = np.concatenate([starts_sim, sim_same[:, None].astype(starts_sim.dtype)], axis=1)
        order = np.argsort(-cand_sim, axis=1, kind="stable")[:, : schedule.starts]
        starts_R, starts_sim = (
            np.take_along_axis(cand_R, order[..., None, None], 1),
            np.take_along_axis(cand_sim, order, 1),
        )
    out = {"sim": [], "R": [], "renders": [], "history": []}
    for i in range(len(z)):
        s, Rb, n, hist = descent_search(z[i], starts_R[i], starts_sim[i], embed, schedule)
        n += int(schedule.same_pose)
        for k, v in zip(out, (s, Rb, n, hist)):
            out[k].append(v)
    return {"start": job["start"]} | {k: np.asarray(v) for k, v in out.items()}


def search_all(jobs: list[dict], workers: int = 1):
    """Yield :func:`search_range` results in job order, in ``workers`` processes."""
    if workers <= 1:
        import torch

        threads = torch.get_num_threads()  # every job encodes with one thread, here as in a worker
        try:
            for job in jobs:
                yield search_range(job)
        finally:
            torch.set_num_threads(threads)
        return
    from aoc_core.runner import workers as pool

    yield from pool.imap(search_range, jobs, workers)


def max_over_others(names: list, parts, normalize_how: str, directions, smooth_k: int) -> dict:
    """Each object's label views against the best of the other objects (paper, Eq. 3): the
    searched ``parts`` (``pair (A, B)``, ``sim``, ``R``, ``renders``, ``history`` of a range of A's
    views in B) -> per object A its raw similarity, the matched object and rotation, the renders,
    the search history and the normalised ambiguity."""
    found = {(a, b): [] for a in names for b in names if b != a}
    for part in parts:
        found[tuple(part["pair"])].append(part)
    results = {}
    for a in names:
        others = [b for b in names if b != a]
        per_other = {
            b: {k: np.concatenate([p[k] for p in found[(a, b)]]) for k in ("sim", "R", "renders", "history")}
            for b in others
        }
        sims = np.stack([per_other[b]["sim"] for b in others])  # (B, N): the max over the other objects
        best = sims.argmax(0)

        def pick(key, per_other=per_other, others=others, best=best):
            return np.stack([per_other[others[j]][key][i] for i, j in enumerate(best)])

        results[a] = {
            "raw_similarity": sims.max(0),
            "matched_R": pick("R"),
            "history": pick("history"),
            "matched_object": np.array([names.index(others[j]) for j in best]),
            "renders": sum(per_other[b]["renders"] for b in others),
        }
        results[a]["ambiguity"] = normalize(results[a]["raw_similarity"], normalize_how, directions, smooth_k)
    return results
