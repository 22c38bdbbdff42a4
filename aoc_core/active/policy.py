"""Decision policies of the active loop: from the views seen since ``reset``, classify or move where.

A policy is fed every view of the object (:meth:`update`, with what
:meth:`aoc_core.active.inference.ActiveClassifier.observe` says about it) and then asked what to do
(:meth:`decide`): classify, with class probabilities, or move to one of the candidate poses. The
loop's limits (moves, revisits, motion cost, when to stop) are the policy's own parameters.

- :class:`PaperPolicy` (``paper``): the paper's rule. The current view's ambiguity is the mean over
  its top-k orientation hypotheses of their label views' ambiguity; below ``threshold`` the
  classifier's answer on that view is final, otherwise the camera moves to the candidate of least
  expected ambiguity (plus ``motion_cost`` per metre) that it has not visited.
- :class:`BeliefPolicy` (``belief``): a posterior over (object, orientation) in the world frame.
  Every view adds its top-k hypotheses of every object (``top_k`` of the classifier), pooled in
  the world frame by the known camera pose, and scores every pooled hypothesis with the codebook
  similarity it predicts in that view, turned into a likelihood by a temperature calibrated on rendered views (the
  ``codebook`` stage's ``calibration.json``); the classifier's posteriors of every view are
  multiplied in, each weighted by how discriminative the view is under the belief (1 - its
  expected ambiguity; nothing past ``trusted_below``, the ambiguity up to which the classifier
  was trained). It classifies when the top class reaches ``confidence``; otherwise it moves
  to the candidate with the largest expected gain in the probability of a correct decision (the
  chance that the view is discriminative under the belief, times what is still uncertain), less
  ``motion_cost`` per metre, and stops when no candidate's gain reaches ``min_gain``. The gain is
  taken under the posterior itself (``plan="posterior"``) or under flatter weights of each
  object's orientations (``tempered``, ``mixture``, ``top_k``: :meth:`BeliefPolicy.planning_weights`).
- :class:`RandomPolicy`: another policy's evidence and stop rule, a seeded random next view (the
  baseline every next-view choice is measured against); :class:`GivenNextView`: the same with the
  next views given in order (the truly least ambiguous first: a next-view choice that knew the truth).

A policy decides from the data it is handed: the views, and the group's :class:`Tables` (the
objects, their label-view ambiguities and codebooks), computed before the loop. Nothing is
rendered or encoded in it. :func:`calibration` scores how far the final class probabilities
of a set of trials are from their accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from aoc_core.active import checks, nbv
from aoc_core.perception import compact


@dataclass(frozen=True)
class Tables:
    """What a policy knows of the group besides the views: the objects, each one's label views
    (``(directions (L, 3), ambiguity (L,))``), its codebook's rows and their rotations (``R9``:
    ``(9, N)``, the rotations flattened), the hypotheses per object, the similarity temperature, and
    each object's row scales when its rows are int8 (:mod:`aoc_core.perception.compact`)."""

    names: list
    labels: list
    rows: list
    R9: list
    top_k: int
    temperature: float
    scales: list | None = None

    def similarity_at(self, j: int, R_m2c: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The similarity of embedding ``z (D,)`` to object ``j``'s codebook entry nearest each of
        the rotations ``R_m2c (M, 3, 3)`` (the entry of the largest trace of ``R_entry^T R``)."""
        idx = np.argmax(np.asarray(R_m2c).reshape(len(R_m2c), 9) @ self.R9[j], axis=1)
        scale = None if self.scales is None or self.scales[j] is None else self.scales[j][idx]
        return compact.dot(self.rows[j][idx], scale, z)

    def world_hypotheses(self, hyps, R_c2w):
        """Object indices ``(H,)`` and object-to-world rotations ``(H, 3, 3)`` of hypotheses in a view."""
        return np.array([self.names.index(h[0]) for h in hyps]), np.stack([R_c2w @ h[1] for h in hyps])


@dataclass
class Choice:
    kind: str  # "classify" or "move"
    probs: np.ndarray  # class probabilities the decision stands on
    next_index: int | None = None  # into the candidates
    score: np.ndarray | None = None  # per candidate: expected ambiguity (paper) or expected gain (belief)


def _log(p: np.ndarray) -> np.ndarray:
    return np.log(np.clip(p, 1e-6, 1.0))


def fused_evidence(views: list[dict]) -> np.ndarray:
    """Log class evidence of several views: each view's log posteriors weighted by 1 - its ambiguity."""
    return sum((1.0 - v["ambiguity"]) * _log(v["probs"]) for v in views)


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


def _unvisited(candidates: nbv.Candidates, visited: list[np.ndarray], tol: float = 1e-3) -> np.ndarray:
    """Candidates whose camera centre is no visited view's (within ``tol`` m)."""
    c = candidates.centres
    if not len(visited):
        return np.ones(len(c), bool)
    return ~(np.linalg.norm(c[:, None, :] - np.asarray(visited)[None], axis=2) < tol).any(1)


@dataclass
class PaperPolicy:
    threshold: float = 0.4
    aggregate: str = "mean"  # expected ambiguity over hypotheses: mean (paper) | max (reference code)
    fuse: bool = False  # decide from every view's posteriors weighted by 1 - ambiguity, not the last view's
    max_moves: int = 3
    motion_cost: float = 0.0
    # expected ambiguities already computed, by view and candidates: the offline replays decide
    # from the same recorded views under every threshold and random run (one dict for all of them)
    _memo: dict | None = field(default=None, repr=False, compare=False)
    name = "paper"

    def reset(self) -> None:
        self.views: list[dict] = []
        self.evidence = None

    def update(self, tables, view: dict) -> None:
        self.views.append(view)
        w = fused_evidence([view])
        self.evidence = w if self.evidence is None else self.evidence + w

    def probs(self) -> np.ndarray:
        return _softmax(self.evidence) if self.fuse else self.views[-1]["probs"]

    def expected(self, tables, view: dict, candidates: nbv.Candidates, target: np.ndarray) -> np.ndarray:
        key = (id(view), id(candidates), id(tables.labels), self.aggregate, np.asarray(target, float).tobytes())
        hit = None if self._memo is None else self._memo.get(key)
        if hit is not None and hit[0] is view and hit[1] is candidates and hit[2] is tables.labels:
            return hit[3]  # the objects held there keep their ids from being reused
        objs, R_wo = tables.world_hypotheses(view["hypotheses"], view["R_c2w"])
        cost = nbv.expected_ambiguity(objs, R_wo, candidates.centres, target, tables.labels, self.aggregate)
        if self._memo is not None:
            cost.setflags(write=False)
            self._memo[key] = (view, candidates, tables.labels, cost)
        return cost

    def decide(self, tables, candidates: nbv.Candidates | None, target: np.ndarray) -> Choice:
        view, probs = self.views[-1], self.probs()
        if (
            candidates is None
            or not len(candidates)
            or view["ambiguity"] < self.threshold
            or len(self.views) > self.max_moves
        ):
            return Choice("classify", probs)
        cost = self.expected(tables, view, candidates, target)
        total = cost + self.motion_cost * np.linalg.norm(candidates.centres - view["centre"], axis=1)
        if np.linalg.norm(candidates.centres[int(np.argmin(total))] - view["centre"]) < 1e-3:
            return Choice("classify", probs, score=cost)  # the current pose is the best there is
        total[~_unvisited(candidates, [v["centre"] for v in self.views])] = np.inf
        if not np.isfinite(total).any():
            return Choice("classify", probs, score=cost)
        return Choice("move", probs, int(np.argmin(total)), cost)


@dataclass
class BeliefPolicy:
    confidence: float = 0.95  # classify once the top class probability reaches this
    min_gain: float = 0.02  # move only where the expected gain in P(correct) pays at least this (after motion cost)
    classifier_weight: float = 1.0  # the classifier's log posteriors, times (1 - ambiguity) of their view
    # a view's evidence about the object counts only up to this ambiguity (split.threshold: the
    # classifier's training views)
    trusted_below: float = 0.5
    temperature: float | None = None  # codebook similarity -> log likelihood; None: the codebook's calibration
    max_moves: int = 3
    motion_cost: float = 0.0
    # joint: the codebooks' likelihoods weigh the objects too | classifier: they rank each object's orientations
    # only | weighted: they weigh the objects by 1 - the view's ambiguity, as the classifier's posteriors are
    evidence: str = "joint"
    # the next view under: the whole posterior | top_k: each object's top_k hypotheses, equally |
    # mixture: half each | tempered: the posterior to the power 1 / plan_temperature
    plan: str = "posterior"
    plan_temperature: float = 2.0
    name = "belief"

    def reset(self) -> None:
        self.views: list[dict] = []
        self.objs = np.zeros(0, int)  # (H,) object of each pooled hypothesis
        self.R_wo = np.zeros((0, 3, 3))  # (H, 3, 3) object-to-world rotations
        self.loglik = np.zeros((0, 0))  # (views, H) codebook log likelihood of each hypothesis in each view
        self.cls = None  # (views, J) the classifier's log posteriors
        self.amb = np.zeros(0)  # (views,) expected ambiguity of each view under the belief

    def _scores(self, tables, view: dict, objs: np.ndarray, R_wo: np.ndarray) -> np.ndarray:
        """Log likelihood of hypotheses ``(objs, R_wo)`` in one view: the similarity of the view's
        embedding to its codebook's entry at the rotation each hypothesis predicts there, / T."""
        T = self.temperature if self.temperature is not None else tables.temperature
        out = np.zeros(len(objs))
        R_m2c = view["fix"].T @ view["R_w2c"] @ R_wo
        for j in range(len(tables.names)):
            sel = objs == j
            if sel.any():
                out[sel] = tables.similarity_at(j, R_m2c[sel], view["z"])
        return out / T

    def update(self, tables, view: dict) -> None:
        new_objs, new_R = tables.world_hypotheses(view["hypotheses"], view["R_c2w"])
        old = [self._scores(tables, v, new_objs, new_R) for v in self.views]  # the new hypotheses in earlier views
        self.objs, self.R_wo = np.concatenate([self.objs, new_objs]), np.concatenate([self.R_wo, new_R])
        self.loglik = np.hstack([self.loglik, np.array(old).reshape(len(self.views), len(new_objs))])
        self.loglik = np.vstack([self.loglik, self._scores(tables, view, self.objs, self.R_wo)[None]])
        self.views.append(view)
        post = self.hypothesis_posterior(tables, with_classifier=False)
        a = float(post @ self._label_ambiguity(tables, view["centre"][None], view["target"])[:, 0])
        self.amb = np.append(self.amb, a)
        row = _log(view["probs"])[None]
        self.cls = row if self.cls is None else np.vstack([self.cls, row])

    def _label_ambiguity(self, tables, centres: np.ndarray, target: np.ndarray) -> np.ndarray:
        """``(H, N)``: the ambiguity of each candidate's view under each pooled hypothesis."""
        v = centres - target
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        return nbv.hypothesis_ambiguity(self.objs, self.R_wo, v, tables.labels)

    def _view_weights(self) -> np.ndarray:
        """``(views,)``: how much each view's evidence about the object counts: 1 - its ambiguity
        under the belief, and nothing past ``trusted_below``. The classifier was trained on views
        up to that ambiguity only; past it its answer is a guess, and a confident one (on the
        side both objects share it says the same for either), which more such views would only
        repeat."""
        return np.where(self.amb <= self.trusted_below, 1.0 - self.amb, 0.0)

    def _class_log_evidence(self, n_classes: int) -> np.ndarray:
        if self.cls is None:
            return np.zeros(n_classes)
        return self.classifier_weight * (self._view_weights()[:, None] * self.cls).sum(0)

    def hypothesis_posterior(self, tables, with_classifier: bool = True) -> np.ndarray:
        """``(H,)`` posterior of the pooled hypotheses: each object's hypotheses share its prior.
        With ``evidence="classifier"`` the codebooks' likelihoods are normalised within each object
        (they say which orientation, not which object), and only the classifier moves the objects;
        with ``evidence="weighted"`` see :meth:`_weighted_posterior`."""
        J = len(tables.names)
        counts = np.bincount(self.objs, minlength=J).astype(float)
        if self.evidence == "weighted":
            return self._weighted_posterior(tables, counts, with_classifier)
        logp = self.loglik.sum(0) - np.log(counts[self.objs])
        if self.evidence == "classifier":
            for j in range(J):
                sel = self.objs == j
                if sel.any():
                    x = logp[sel]
                    logp[sel] = x - (x.max() + np.log(np.exp(x - x.max()).sum()))
        if with_classifier:
            logp = logp + self._class_log_evidence(J)[self.objs]
        return _softmax(logp)

    def _weighted_posterior(self, tables, counts: np.ndarray, with_classifier: bool) -> np.ndarray:
        """``evidence="weighted"``: each view's codebook likelihood split into what it says about the
        orientation (within each object) and about the object (each object's log-sum-exp), the
        latter weighted by 1 - the view's ambiguity under the belief, as the classifier's posteriors
        are: at a view that shows no difference the other object imitates this one, so its
        likelihood ratio between the objects is noise. A view not weighted yet counts for its
        orientation only."""
        J = len(tables.names)
        w = np.zeros(len(self.loglik))
        w[: len(self.amb)] = self._view_weights()
        per_object = np.full((len(self.loglik), J), -np.inf)
        for j in range(J):
            sel = self.objs == j
            if sel.any():
                x = self.loglik[:, sel]
                top = x.max(1, keepdims=True)
                per_object[:, j] = (top + np.log(np.exp(x - top).sum(1, keepdims=True)))[:, 0] - np.log(counts[j])
        logp = (self.loglik - per_object[:, self.objs] + w[:, None] * per_object[:, self.objs]).sum(0) - np.log(
            counts[self.objs]
        )
        if with_classifier:
            logp = logp + self._class_log_evidence(J)[self.objs]
        return _softmax(logp)

    def planning_weights(self, tables) -> np.ndarray:
        """``(H,)``: the weights of the pooled hypotheses that the next view is planned under.
        ``tempered`` and ``mixture`` keep each object's share of the posterior and flatten only
        its orientations: a few views of a shared side make the codebooks sure of a wrong
        orientation (a box turned half round looks the same there), and a next view chosen for
        that orientation alone shows the shared side again."""
        post = self.hypothesis_posterior(tables)
        if self.plan == "posterior":
            return post
        out = np.zeros_like(post)
        for j in range(len(tables.names)):
            sel = np.flatnonzero(self.objs == j)
            if not len(sel):
                continue
            mass, within = post[sel].sum(), post[sel] / max(post[sel].sum(), 1e-300)
            top = np.zeros(len(sel))  # its top_k hypotheses, equally
            top[np.argsort(-within, kind="stable")[: tables.top_k]] = 1.0 / min(tables.top_k, len(sel))
            if self.plan == "top_k":  # every object's top_k equally, whatever its posterior
                out[sel] = top
            elif self.plan == "mixture":
                out[sel] = mass * 0.5 * (within + top)
            else:  # tempered
                out[sel] = mass * _softmax(np.log(np.maximum(within, 1e-300)) / self.plan_temperature)
        return out / out.sum()

    def probs_of(self, tables) -> np.ndarray:
        return np.bincount(self.objs, weights=self.hypothesis_posterior(tables), minlength=len(tables.names))

    def decide(self, tables, candidates: nbv.Candidates | None, target: np.ndarray) -> Choice:
        probs = self.probs_of(tables)
        if (
            candidates is None
            or not len(candidates)
            or probs.max() >= self.confidence
            or len(self.views) > self.max_moves
        ):
            return Choice("classify", probs)
        post = self.planning_weights(tables)
        discriminative = post @ (1.0 - self._label_ambiguity(tables, candidates.centres, target))
        gain = discriminative * (1.0 - probs.max())
        value = gain - self.motion_cost * np.linalg.norm(candidates.centres - self.views[-1]["centre"], axis=1)
        value[~_unvisited(candidates, [v["centre"] for v in self.views])] = -np.inf
        best = int(np.argmax(value))
        if not np.isfinite(value[best]) or value[best] < self.min_gain:
            return Choice("classify", probs, score=gain)
        return Choice("move", probs, best, gain)


@dataclass
class _OtherNextView:
    """``base``'s evidence and stop rule, another rule for the next view (``pick``)."""

    base: PaperPolicy | BeliefPolicy

    def reset(self) -> None:
        self.base.reset()

    def update(self, tables, view: dict) -> None:
        self.base.update(tables, view)

    def decide(self, tables, candidates: nbv.Candidates | None, target: np.ndarray) -> Choice:
        choice = self.base.decide(tables, candidates, target)
        if choice.kind != "move":
            return choice
        return Choice("move", choice.probs, self.pick(_unvisited(candidates, [v["centre"] for v in self.base.views])))

    @property
    def views(self):
        return self.base.views


@dataclass
class RandomPolicy(_OtherNextView):
    """``base``'s evidence and stop rule, a random unvisited candidate as the next view."""

    seed: int | tuple = 0
    name = "random"

    def reset(self) -> None:
        super().reset()
        self.rng = np.random.default_rng(self.seed)

    def pick(self, free: np.ndarray) -> int:
        return int(self.rng.choice(np.flatnonzero(free)))


@dataclass
class GivenNextView(_OtherNextView):
    """``base``'s evidence and stop rule, the next view the first unvisited candidate of ``order``
    (e.g. the candidates in order of their true ambiguity: a choice by ambiguity that knew the truth)."""

    order: np.ndarray = None  # candidate indices, the first preferred
    name = "given"

    def pick(self, free: np.ndarray) -> int:
        return int(next(i for i in self.order if free[i]))


POLICIES = {"paper": PaperPolicy, "belief": BeliefPolicy}


# the rule of every option a policy takes: (lowest, highest, integer, allowed words)
OPTION_RULES = {
    "threshold": (0.0, 1.0, False, None), "trusted_below": (0.0, 1.0, False, None),
    "confidence": (0.0, 1.0, False, None), "min_gain": (None, None, False, None),
    "classifier_weight": (0.0, None, False, None), "max_moves": (0, None, True, None),
    "motion_cost": (0.0, None, False, None), "temperature": (0.0, None, False, None),
    "aggregate": (None, None, False, ("mean", "max")), "plan_temperature": (0.0, None, False, None),
    "plan": (None, None, False, ("posterior", "top_k", "mixture", "tempered")),
    "evidence": (None, None, False, ("joint", "classifier", "weighted")), "fuse": (None, None, False, (True, False)),
}  # fmt: skip


def check_options(options: dict) -> None:
    """One line naming an option that no policy takes, or a value out of its range."""
    known = {k for cls in POLICIES.values() for k in cls.__dataclass_fields__ if not k.startswith("_")}
    for k, v in options.items():
        if k not in known:
            raise ValueError(f"unknown option {k!r}; the policies take {sorted(known)}")
        lo, hi, integer, words = OPTION_RULES.get(k, (None, None, False, None))
        if words is not None:
            checks.choice(v, k, words)
        elif not (k == "temperature" and v is None):
            checks.number(v, k, lo, hi, integer=integer, open_lo=k in ("confidence", "temperature", "plan_temperature"))


def make(name: str, **options) -> PaperPolicy | BeliefPolicy:
    """The policy called ``name`` with the options it takes (those of the other policy are ignored,
    so one set of options serves both; a name neither takes is an error)."""
    if name not in POLICIES:
        raise ValueError(f"policy: must be one of {sorted(POLICIES)}, got {name!r}")
    check_options(options)
    cls = POLICIES[name]
    return cls(**{k: v for k, v in options.items() if k in cls.__dataclass_fields__ and not k.startswith("_")})


def with_limits(policy, **changes):
    """A copy of ``policy`` (fresh state) with some parameters changed, e.g. ``max_moves``."""
    if isinstance(policy, RandomPolicy):
        return RandomPolicy(with_limits(policy.base, **changes), policy.seed)
    return replace(policy, **changes)


def calibration(conf: list[float], correct: list[bool], bins: int = 10) -> dict:
    """Expected calibration error over ``bins`` equal-width confidence bins, and the mean negative
    log-likelihood of the truth (``conf`` is the probability given to the answer)."""
    conf, correct = np.asarray(conf, float), np.asarray(correct, bool)
    if not len(conf):
        return {"ece": float("nan"), "nll": float("nan")}
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(conf, edges[1:-1]), 0, bins - 1)
    ece = sum(
        abs(correct[which == b].mean() - conf[which == b].mean()) * (which == b).mean()
        for b in range(bins)
        if (which == b).any()
    )
    # with two or more classes the truth's probability is conf when right; when wrong at most 1 - conf
    p_truth = np.where(correct, conf, np.clip(1.0 - conf, 1e-6, 1.0))
    return {"ece": float(ece), "nll": float(-np.log(np.clip(p_truth, 1e-6, 1.0)).mean())}
