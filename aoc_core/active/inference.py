"""The object a robot program calls: classify the current view, or say where to move next.

    clf = aoc.app.active_classifier("foodboxes", preset="cpu", policy="belief")   # the artifacts of that config
    clf.reset()                                          # a new object
    decision = clf.step(rgb, K, R_w2c, t_w2c, object_position, candidates)
    if decision.kind == "classify": print(decision.label, decision.confidence)
    else: move the camera to (decision.next_R_w2c, decision.next_t_w2c) and call step again

One step: crop the object (from its known position; without one, found in the depth image by
:mod:`aoc_core.perception.tabletop`, the table plane and what stands on it; or pass ``detector``, e.g.
:func:`aoc_core.perception.detection.faster_rcnn`, to find it in the image instead), encode the crop with
the group's encoder, take the top-k orientation hypotheses of every object's codebook, compute the
view's ambiguity (the mean over the hypotheses of the ambiguity of their label views, as in the
paper) and the classifier's posteriors (:meth:`ActiveClassifier.observe`); then the policy
(:mod:`aoc_core.active.policy`: ``paper``, the paper's rule, or ``belief``, a posterior over object and
orientation fused over every view since :meth:`reset`) decides from all the views so far: classify,
or move to one of ``candidates``. With ``fuse=True`` the paper policy decides from the classifier's
posteriors over every view visited since :meth:`reset`, each weighted by ``1 - its ambiguity``,
instead of the last view alone. With ``memory=True`` the orientation
hypotheses are checked against every view since :meth:`reset` (the object does not move): the
hypotheses of all those views are pooled in the world frame, each is scored by the mean cosine
similarity between each view's embedding and its codebook's entry for the rotation that hypothesis
predicts in that view, and the top-k per object by that score replace the current view's own.

Several groups at once: :class:`aoc_core.active.grouped.GroupedActiveClassifier` lets the group
classifier (``make groups``) tell which group the object belongs to, and that group's
ActiveClassifier do the rest.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from aoc_core.active import checks, nbv
from aoc_core.active import policy as policy_module
from aoc_core.data import artifacts, bop, store
from aoc_core.perception import classifier, encoders, tabletop
from aoc_core.perception.codebook import Codebook
from aoc_core.perception.compact import FileRows, compact, dot, project
from aoc_core.perception.detection import Detector, NoObjectFound
from aoc_core.sim import render


@dataclass
class Decision:
    kind: str  # "classify" or "move"
    ambiguity: float  # of the current view
    probs: np.ndarray  # classifier posteriors of the current view (fused ones when fuse=True)
    label: str | None = None
    confidence: float | None = None
    hypotheses: list = field(default_factory=list)  # (object, R_m2c (3, 3), similarity), best first per object
    next_index: int | None = None  # into the candidates
    next_R_w2c: np.ndarray | None = None
    next_t_w2c: np.ndarray | None = None
    expected_ambiguity: np.ndarray | None = None  # per candidate (paper policy)
    expected_gain: np.ndarray | None = None  # per candidate (belief policy)
    group: str | None = None  # with GroupedActiveClassifier: the group the object was taken for
    group_confidence: float | None = None
    repeated: bool = False  # step() got a view it had already seen: this is the last answer again


# a view within this of one seen since reset() adds nothing: a robot whose move failed sends it again
SAME_POSE_M, SAME_POSE_DEG = 0.005, 1.0


def picture_digest(rgb: np.ndarray) -> bytes:
    """What tells one picture from another: a hash of its pixels (about 2 ms for 640 x 480)."""
    return hashlib.blake2b(np.ascontiguousarray(rgb).data, digest_size=16).digest()


def axis_correction(t: np.ndarray) -> np.ndarray:
    """The rotation taking the optical axis to the ray through ``t``: a codebook rotation (object on
    the axis) becomes the object's rotation in the camera when it is off-axis."""
    from scipy.spatial.transform import Rotation

    z = np.array([0.0, 0.0, 1.0])
    ray = t / np.linalg.norm(t)
    axis = np.cross(z, ray)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / s * np.arctan2(s, z @ ray)).as_matrix()


DEFAULT_TEMPERATURE = 0.02  # codebook similarity -> log likelihood, when a codebook has no calibration
COARSE_STEP = 4  # the coarse pass matches every 4th direction of the codebooks (every in-plane angle)
FINE_RADIUS = 2.5  # the fine pass: the directions within this many grid steps of the coarse pass's best
FINE_SEEDS = 8  # around the coarse pass's best this many entries
REFINE = 16  # rounded rows (float16, int8) shortlist this many entries an object; the rows as written rank them


def refine_count(refine: int | None, dims: int | None, dtype: str) -> int:
    """How many entries an object's search scores again with the rows as written: ``refine``, or
    :data:`REFINE` by default; 0 for the rows as written (nothing to refine)."""
    if refine is not None:
        checks.number(refine, "codebook_refine", lo=0, integer=True)
    if dims is None and dtype == "float32":
        return 0
    return REFINE if refine is None else int(refine)


def _coarse_first(n: int, coarse: np.ndarray) -> np.ndarray:
    """The entries ``0..n-1`` with ``coarse`` first, each part in its order as written."""
    rest = np.ones(n, bool)
    rest[coarse] = False
    return np.concatenate([np.asarray(coarse), np.flatnonzero(rest)])


def _reordered(book: Codebook, order: np.ndarray) -> Codebook:
    """``book`` with its entries (rows, rotations, int8 scales) in ``order``."""
    scale = getattr(book, "scale", None)
    return replace(
        book, embeddings=book.embeddings[order], R=book.R[order], **({} if scale is None else {"scale": scale[order]})
    )


def _top(x: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` largest of ``x``, largest first (ties: the lower index first)."""
    k = min(k, len(x))
    part = np.argpartition(-x, k - 1)[:k] if k < len(x) else np.arange(len(x))
    return part[np.lexsort((part, -x[part]))]


@functools.cache
def _blas():
    """numpy's BLAS libraries, found once (a ``ThreadpoolController`` takes milliseconds to make)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@contextlib.contextmanager
def _one_thread_each():
    """torch and numpy's BLAS on one thread inside, as they were after. The policy's products are
    small; OpenBLAS's threads spin while they wait, so beside a busy process they cost more than
    they share (a step of foodboxes: 54 ms against 28 ms beside a ``nice -n 19`` loop)."""
    with encoders.one_thread(), _blas().limit(limits=1, user_api="blas"):
        yield


_TRUNKS: dict = {}  # frozen trunks by their weights: the groups of one process share one
_TRUNKS_LOCK = threading.Lock()


def _frozen_trunk(net, x):
    """:func:`~aoc_core.perception.encoders.freeze` of ``net`` on oneDNN for inputs shaped as ``x``,
    once per process for the same weights (every group's encoder is the same ImageNet trunk)."""
    digest = hashlib.sha256(repr(tuple(x.shape)).encode())
    for name, t in net.state_dict().items():
        digest.update(name.encode())
        digest.update(t.detach().cpu().contiguous().numpy().tobytes())
    with _TRUNKS_LOCK:
        key = digest.hexdigest()
        if key not in _TRUNKS:
            _TRUNKS[key] = encoders.freeze(net, x, onednn=True)
        return _TRUNKS[key]


def _compiled(encoder, net):
    """Copies of a feature-map encoder and of the classifier head on its trunk, each frozen by
    TorchScript (:func:`~aoc_core.perception.encoders.freeze`), the trunk's convolutions on oneDNN
    (it pays for one crop; not on the head's small maps). The same function up to float rounding
    (about 1e-5 on the class probabilities), a quarter less time a step on one core. The copies
    share the weights they do not change with ``encoder`` and ``net``."""
    import copy

    import torch

    enc, head = copy.copy(encoder), copy.copy(net)
    head._modules = dict(net._modules)  # its own table of parts: the frozen head replaces the head there alone
    x = torch.zeros(1, 3, encoder.input_px, encoder.input_px)
    enc.run = _frozen_trunk(encoder.net, x)
    with torch.no_grad():
        head.head = encoders.freeze(net.head, encoder.net(x))
    return enc, head


def _posteriors_each(net, trunk) -> np.ndarray:
    """:func:`~aoc_core.perception.classifier.predict_trunk` of several crops' trunk maps, each row
    to the bit what its crop gets alone: the head in one pass (its arithmetic is per crop), the last
    linear layer row by row (a matrix product of several rows rounds otherwise than one row's), so
    that a robot's answer never depends on whose steps ran with its own."""
    import torch

    if net.training:
        net.eval()
    F = torch.nn.functional
    with torch.no_grad():
        pooled = F.adaptive_avg_pool2d(net.head(trunk), 1).flatten(1)
        return F.softmax(torch.cat([net.fc(pooled[i : i + 1]) for i in range(len(pooled))]), 1).numpy()


POLICY_KEYS = ("threshold", "aggregate", "confidence", "min_gain", "classifier_weight", "max_moves", "motion_cost")


def policy_options(active, trusted_below: float) -> dict:
    """Every policy's options from an ``active`` config (a mapping) and the classifier's training
    threshold (``split.threshold``: up to which ambiguity the belief trusts a view)."""
    return {k: active[k] for k in POLICY_KEYS} | {
        "trusted_below": trusted_below,
        "evidence": active["evidence"],
        "plan": active["plan"],
        "plan_temperature": active["plan_temperature"],
    }


def options_from_config(active, trusted_below: float) -> dict:
    """The options of :meth:`ActiveClassifier.from_artifacts` that an ``active`` config gives:
    the classifier ``make active`` evaluates and ``make serve`` serves."""
    keys = ("top_k", "spread_deg", "box_pass", "memory", "policy", "codebook_dims", "codebook_dtype", "codebook_refine")
    return {k: active[k] for k in keys} | policy_options(active, trusted_below)


class ActiveClassifier:
    """``policy``: ``"paper"`` (default), ``"belief"``, or a policy object of :mod:`aoc_core.active.policy`;
    ``threshold``, ``aggregate``, ``fuse``, ``confidence``, ``min_gain``, ``max_moves``,
    ``motion_cost`` ... are handed to the policy made by name (each takes its own).
    ``codebook_dims``, ``codebook_dtype``: hold the codebooks' rows in that many principal
    directions of the group's rows, as float32, float16 or int8 (:mod:`aoc_core.perception.compact`;
    None and float32: as the codebook stage wrote them). ``codebook_refine``: the rounded rows' best
    entries an object that the rows as written, kept in a temporary file, score again
    (:func:`refine_count`; None: 16). With it, a view's embedding stays in the encoder's axes and
    each search projects it on the rows' basis itself. ``box_pass``: the final crop is the hull's
    box under the first crop's best hypothesis of the codebooks' coarse pass (``"coarse"``) or
    after the fine pass (``"fine"``: nearer the training crop, one fine search more a view)."""

    def __init__(
        self,
        names,
        encoder,
        codebooks,
        labels,
        net,
        hulls,
        size: int,
        crop_scale: float,
        top_k: int = 3,
        spread_deg: float = 0.0,
        box_pass: str = "coarse",
        detector: Detector | None = None,
        memory: bool = False,
        policy="paper",
        temperature: float = DEFAULT_TEMPERATURE,
        threads: int | None = 1,
        coarse: list[np.ndarray] | None = None,
        codebook_dims: int | None = None,
        codebook_dtype: str = "float32",
        codebook_refine: int | None = None,
        net_size: int | None = None,
        **policy_options,
    ):
        import torch

        checks.number(top_k, "top_k", lo=1, integer=True)
        self.spread_deg = float(checks.number(spread_deg, "spread_deg", lo=0, hi=180))
        self.box_pass = checks.choice(box_pass, "box_pass", ("fine", "coarse"))
        if threads is not None:
            checks.number(threads, "threads", lo=1, integer=True)
        checks.number(temperature, "temperature", lo=0, open_lo=True)
        if codebook_dims is not None:
            checks.number(codebook_dims, "codebook_dims", lo=1, integer=True)
        self.refine = refine_count(codebook_refine, codebook_dims, codebook_dtype)
        exact = [b.embeddings for b in codebooks] if self.refine else None
        codebooks = compact(codebooks, codebook_dims, codebook_dtype)  # the rows a step multiplies: fewer bytes
        # the coarse entries first: the rough pass multiplies the first rows in place, no copy of a
        # quarter of them; the fine pass looks its entries up in the order as written
        self._written = None
        if coarse is not None:
            orders = [_coarse_first(len(b.R), c) for b, c in zip(codebooks, coarse)]
            codebooks = [_reordered(b, o) for b, o in zip(codebooks, orders)]
            exact = None if exact is None else [e[o] for e, o in zip(exact, orders)]
            self._written = [np.argsort(o) for o in orders]  # an entry as written -> its row here
            coarse = [np.arange(len(c)) for c in coarse]
        self.names, self.encoder, self.codebooks, self.labels, self.net = names, encoder, codebooks, labels, net
        self.hulls, self.size, self.crop_scale, self.detector = hulls, size, crop_scale, detector
        # the classifier's own crop side (model.json's size) when it sees finer views than the encoder
        self.net_size = size if net_size is None else int(checks.number(net_size, "net_size", lo=16, integer=True))
        self.top_k, self.memory, self.temperature, self.threads = top_k, memory, temperature, threads
        # the codebooks' rows, for torch's matrix-vector products (on the networks' one thread) and as
        # numpy views of the same memory, and the entries the first, rough crop is matched against
        # (every entry when None)
        self._rows = [torch.from_numpy(np.ascontiguousarray(b.embeddings)) for b in codebooks]  # float32, 16 or int8
        self._rows_np = [r.numpy() for r in self._rows]
        self._scale = [getattr(b, "scale", None) for b in codebooks]  # int8 rows: each row's scale
        # the rows as written, in the same order, out of memory: what a shortlist is scored with
        self._exact = None if exact is None else [FileRows(e) for e in exact]
        self.coarse = coarse
        self._coarse_rows = None if coarse is None else [r[: len(c)] for r, c in zip(self._rows, coarse)]
        self._coarse_scale = (
            None if coarse is None else [None if s is None else s[: len(c)] for s, c in zip(self._scale, coarse)]
        )
        # the fine pass's neighbourhoods, once: each entry's viewing direction in the object frame
        # (in-plane turns keep it), and for every direction the directions within FINE_RADIUS grid steps
        self._dir_of, self._near = [], []
        for b in codebooks:
            dirs, self_dir = np.unique(np.round(b.R[:, 2, :], 4), axis=0, return_inverse=True)
            self._dir_of.append(self_dir.ravel())
            self._near.append(dirs @ dirs.T >= np.cos(FINE_RADIUS * np.sqrt(4 * np.pi / len(dirs))))
        # the fine pass walks the entries in their order as written (ties resolve as in the artifact)
        self._written_dir = None if coarse is None else [d[w] for d, w in zip(self._dir_of, self._written)]
        self._R9 = [
            np.ascontiguousarray(b.R.reshape(len(b.R), 9).T) for b in codebooks
        ]  # (9, N): nearest entry by one product
        # one trunk pass a view for the encoder and the classifier, when both see the same crop
        self.shared = classifier.shares_trunk(net, encoder) and self.net_size == self.size
        # what a step runs: with a shared trunk, compiled copies (the same function, to float
        # rounding); encoder and net stay as given
        self.step_encoder, self.step_net = _compiled(encoder, net) if self.shared else (encoder, net)
        self.policy = policy_module.make(policy, **policy_options) if isinstance(policy, str) else policy
        self.radius = max(float(np.linalg.norm(h, axis=1).max()) for h in hulls)
        self.reset()

    @classmethod
    def from_artifacts(cls, paths: dict[str, Path], verify: bool = True, **options) -> ActiveClassifier:
        """From the artifact folders of one group: ``cleanup``, ``render``, ``encoder``,
        ``codebook``, ``rank`` and ``classifier``. ``verify``: first check every file of them
        against its manifest's sha256 (:class:`~aoc_core.data.store.ArtifactError` naming a damaged one),
        so that damaged weights are never loaded onto a robot."""

        if verify:
            for stage in ("cleanup", "render", "encoder", "codebook", "rank", "classifier"):
                store.check_intact(Path(paths[stage]))

        names, net = classifier.load_model(paths["classifier"])
        net_size = artifacts.model_info(paths["classifier"])["size"]
        encoder = encoders.load(paths["encoder"])
        settings = render.settings_of(paths["render"])
        books, labels, hulls = [], [], []
        coarse = []
        for n in names:
            g = artifacts.codebook(Path(paths["codebook"]), n)
            books.append(Codebook(g["embeddings"][:], g["R"][:]))
            coarse.append(np.flatnonzero(g["direction_index"][:] % COARSE_STEP == 0))
            r = artifacts.rank(Path(paths["rank"]), n)
            labels.append((r["direction"][:], r["ambiguity"][:]))
            hulls.append(artifacts.hull(Path(paths["cleanup"]), n))
        found = {
            "temperature": artifacts.temperature(paths["codebook"]),
            "trusted_below": artifacts.training_threshold(paths["classifier"]),
        }  # the belief trusts the views it was trained on
        options = {k: v for k, v in found.items() if v is not None} | options  # what the caller gives wins
        return cls(
            names,
            encoder,
            books,
            labels,
            net,
            hulls,
            settings.size,
            settings.crop_scale,
            **({"coarse": coarse, "net_size": net_size} | options),
        )

    def fork(self) -> ActiveClassifier:
        """A classifier with a state of its own (its own belief, its own views) that shares every
        table and network with this one: one per robot or server session, at no memory cost."""
        import copy

        other = copy.copy(self)
        other.policy = copy.deepcopy(self.policy)
        other.reset()
        return other

    def reset(self) -> None:
        """Forget the views of the previous object."""
        self.policy.reset()
        self._views, self._pool = [], []  # (z, R_w2c, axis correction) per view; (object, R_wo) hypotheses
        self._seen, self._last = [], None  # what step() was given since: (R_w2c, camera centre, picture digest)
        self.last_box = None  # the crop box of the last view

    # ------------------------------------------------------------------ pieces of a step
    def detect(self, rgb: np.ndarray) -> np.ndarray:
        """The detector's box ``(x0, y0, x1, y1)`` in one image; :class:`NoObjectFound` if none."""
        box = self.detector(rgb)
        if box is None:
            raise NoObjectFound(
                "the detector found no object in the image; move the camera or lower its score_threshold"
            )
        return np.asarray(box, float)

    def first_box(
        self, rgb: np.ndarray, K: np.ndarray, t_obj_cam: np.ndarray, box: np.ndarray | None = None
    ) -> np.ndarray:
        """The detector's box (``box`` when one already ran on this image) squared as the training
        crops are, or without one a square around the projection of the object's bounding sphere."""
        if self.detector is not None or box is not None:
            return bop.square_box(self.detect(rgb) if box is None else np.asarray(box, float), self.crop_scale)
        return bop.sphere_box(K, t_obj_cam, self.radius, self.crop_scale)

    def crop(self, rgb: np.ndarray, K: np.ndarray, t_obj_cam: np.ndarray, box: np.ndarray | None = None) -> np.ndarray:
        """The crop the AAE and the classifier see: the detector's box, or from the known position
        a first box from the bounding sphere, then the box of the hull under the best orientation
        hypothesis of that first crop (what the training crops are; :meth:`_hull_crop`).
        ``last_box`` keeps the box, to show."""
        self.last_box = self.first_box(rgb, K, t_obj_cam, box)
        first = bop.crop_square(rgb, self.last_box, self.size)
        if self.detector is not None or box is not None:
            return first
        return self._hull_crop(rgb, K, t_obj_cam, first, self._embed(first[None]))

    def _embed(self, crops: np.ndarray) -> np.ndarray:
        """Query rows ``(N, D)`` of crops in the codebooks' space (a compact codebook's basis). The
        feature-map encoder's arithmetic is per crop, so its crops go through in one pass; others
        (the AAE's last linear layer) one at a time, so that each row is what its crop gets alone."""
        if self.step_encoder.kind == "mobilenet":
            return self._query(self.step_encoder.encode(crops))
        return self._query(np.concatenate([self.step_encoder.encode(c[None]) for c in crops]))

    def _query(self, z: np.ndarray) -> np.ndarray:
        """A view's embedding as the step keeps it: in the rows' basis, or in the encoder's own axes
        when the rows as written score the hypotheses (each search projects it)."""
        return np.asarray(z, np.float32) if self._exact is not None else project(self.codebooks, z)

    def _hull_crop(self, rgb, K, t_obj_cam, first: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The crop of the hull's box under the first crop's best hypothesis (embedding ``z (1,
        D)``), of the coarse pass alone (``box_pass="coarse"``) or after the fine pass (``"fine"``,
        a fine search more a view). The codebooks' templates are crops of that box under the true
        pose; the fine pass's box lies nearer it (docs/active.md has both measured)."""
        hyps = self.hypotheses(first, t_obj_cam, z, coarse=self.box_pass == "coarse")
        j, R, _ = max(hyps, key=lambda h: h[2])
        self.last_box = self.hull_box(j, K, R, t_obj_cam)
        return bop.crop_square(rgb, self.last_box, self.size)

    def hull_box(self, name: str, K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray) -> np.ndarray:
        """The box of object ``name``'s hull under the pose ``(R_m2c, t_m2c)``, squared and scaled
        as the training crops are: under the true pose, the box its codebook's templates show."""
        return bop.box_from_pose(K, R_m2c, t_m2c, self.hulls[self.names.index(name)], self.crop_scale)

    def hypotheses(
        self, crop: np.ndarray, t_obj_cam: np.ndarray, z: np.ndarray | None = None, coarse: bool = False
    ) -> list:
        """Top-k (object, R_m2c, similarity) of every object's codebook for one crop (or its
        embedding ``z (1, D)`` in the codebooks' space). Coarse to fine: the coarse subset of the
        entries first, then every entry whose direction is near one of its top-k (``coarse``: the
        coarse pass only)."""
        import torch

        z = self._embed(crop[None]) if z is None else z
        full = np.asarray(z, np.float32)[0]  # in the rows' basis, or in the encoder's axes with the rows as written
        z = torch.from_numpy(full if self._exact is None else project(self.codebooks, full[None])[0])
        zq = z.to(self._rows[0].dtype)  # the searches in the rows' type; the similarities returned in float32
        fix = axis_correction(t_obj_cam)
        out = []
        for j, (n, book) in enumerate(zip(self.names, self.codebooks)):
            scale = self._scale[j]
            if self.coarse is None:
                idx, rows, rows_scale = np.arange(len(book.R)), self._rows[j], scale
            else:
                idx, rows, rows_scale = self.coarse[j], self._coarse_rows[j], self._coarse_scale[j]
            sims = self._search(rows, rows_scale, zq, z)
            if not coarse and self.coarse is not None:
                # the fine pass: every entry whose direction is near one of the coarse pass's best
                if self._exact is None:
                    seeds = idx[_top(sims, FINE_SEEDS)]
                else:
                    seeds = self._rescored(j, idx, sims, FINE_SEEDS, full)[0]
                if self.spread_deg:  # and the best coarse entries apart from the best: other orientations
                    seeds = np.concatenate([seeds, self._apart(j, idx, sims, self.top_k)[1:]])
                near_dir = self._near[j][self._dir_of[j][seeds]].any(0)
                idx = self._written[j][np.flatnonzero(near_dir[self._written_dir[j]])]
                # numpy's gather: the same rows, to the byte, in a tenth of torch.index_select's worst time
                near = torch.from_numpy(self._rows_np[j][idx])
                sims = self._search(near, None if scale is None else scale[idx], zq, z)
            if self._exact is not None and not self.spread_deg:
                best, exact = self._rescored(j, idx, sims, self.top_k, full)
                sims = dot(exact, None, full)
            else:
                best = self._apart(j, idx, sims, self.top_k) if self.spread_deg else idx[_top(sims, self.top_k)]
                sims = self._similarities(j, best, full)
            out += [(n, fix @ book.R[i], float(s)) for i, s in zip(best, sims)]  # best first
        return out

    def _apart(self, j: int, idx: np.ndarray, sims: np.ndarray, k: int) -> np.ndarray:
        """Up to ``k`` of object ``j``'s entries ``idx``: the best by ``sims``, then each next best at
        least ``spread_deg`` of rotation from those taken. A side two orientations share (a box
        turned half round) matches both; the best's neighbours would all say one of them."""
        order = idx[np.lexsort((np.arange(len(sims)), -sims))]  # best first; ties: the lower index first
        R, picked = self.codebooks[j].R, [order[0]]
        limit = 1.0 + 2.0 * np.cos(np.radians(self.spread_deg))  # trace of R_a^T R_b at that angle
        free = np.ones(len(order), bool)
        while len(picked) < k:
            free &= np.einsum("nij,ij->n", R[order], R[picked[-1]]) < limit
            if not free.any():
                break
            picked.append(order[np.argmax(free)])
        return np.array(picked)

    def _similarities(self, j: int, entries: np.ndarray, full: np.ndarray) -> np.ndarray:
        """The similarities of object ``j``'s ``entries`` to the query ``full``: by the rows as
        written when they are kept (``full`` in the encoder's axes), else by the rows held."""
        if self._exact is not None:
            return dot(self._exact[j][entries], None, full)
        scale = self._scale[j]
        return dot(self._rows_np[j][entries], None if scale is None else scale[entries], full)

    def _rescored(self, j: int, idx: np.ndarray, sims: np.ndarray, k: int, full: np.ndarray) -> tuple:
        """The ``k`` best entries ``idx`` of object ``j`` and their rows as written, best first: the
        compact rows' similarities ``sims`` shortlist ``refine`` of them, the rows as written and the
        query ``full`` in the encoder's axes rank the shortlist. Both passes are ranked so: the fine
        pass's neighbourhood is that of the rows as written, not of the rounded ones."""
        short = idx[_top(sims, max(self.refine, k))]
        exact = self._exact[j][short]
        order = _top(exact @ full, k)
        return short[order], exact[order]

    @staticmethod
    def _search(rows, scale, zq, z) -> np.ndarray:
        """The similarities of ``rows (M, d)`` (a tensor) to the query: torch's product in the rows'
        type (``zq``), or for int8 rows numpy's in float32 (``z``) times their ``scale``."""
        import torch

        return torch.mv(rows, zq).numpy() if scale is None else dot(rows.numpy(), scale, z.numpy())

    @property
    def tables(self) -> policy_module.Tables:
        """What the policy is handed besides the views: the group's objects, label views and codebooks."""
        if self._exact is not None:  # the rows as written score every hypothesis
            return policy_module.Tables(self.names, self.labels, self._exact, self._R9, self.top_k, self.temperature)
        return policy_module.Tables(
            self.names, self.labels, self._rows_np, self._R9, self.top_k, self.temperature, self._scale
        )

    def similarity_at(self, j: int, R_m2c: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The similarity of embedding ``z (D,)`` to object ``j``'s codebook entry nearest each of
        the rotations ``R_m2c (M, 3, 3)``."""
        return self.tables.similarity_at(j, R_m2c, z)

    def _threads(self):
        """torch and numpy's BLAS on ``threads`` threads inside (one by default: one picture is too
        little work to share; BLAS threads beside a busy neighbour made a step twice as slow)."""
        return _one_thread_each() if self.threads == 1 else contextlib.nullcontext()

    def verified_hypotheses(self, R_w2c: np.ndarray) -> list:
        """The top-k (object, R_m2c in the current view, score) per object among the pooled
        hypotheses of every view since :meth:`reset`, scored against all those views."""
        objs = np.array([self.names.index(n) for n, _ in self._pool])
        R_wo = np.stack([R for _, R in self._pool])
        score = np.zeros(len(objs))
        tables = self.tables
        for z, Rw2c, fix in self._views:
            for j in range(len(self.codebooks)):
                sel = objs == j
                score[sel] += tables.similarity_at(j, fix.T @ Rw2c @ R_wo[sel], z)
        score /= len(self._views)
        out = []
        for j, n in enumerate(self.names):
            sel = np.flatnonzero(objs == j)
            best = sel[np.argsort(-score[sel], kind="stable")[: self.top_k]]
            out += [(n, R_w2c @ R_wo[i], float(score[i])) for i in best]
        return out

    def view_ambiguity(self, hyps: list, R_c2w: np.ndarray, cam_centre: np.ndarray, target: np.ndarray) -> float:
        """Mean ambiguity of the current view under the hypotheses (the paper's Eq. for inference)."""
        objs, R_wo = self.world_hypotheses(hyps, R_c2w)
        return float(nbv.expected_ambiguity(objs, R_wo, cam_centre[None], target, self.labels, "mean")[0])

    def world_hypotheses(self, hyps, R_c2w):
        """Object indices ``(H,)`` and object-to-world rotations ``(H, 3, 3)`` of hypotheses in a view."""
        return self.tables.world_hypotheses(hyps, R_c2w)

    # ------------------------------------------------------------------ the step
    def locate(
        self, depth: np.ndarray, K: np.ndarray, R_w2c: np.ndarray, t_w2c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The object's position in the world and its box in the image, found in the depth image
        (:func:`aoc_core.perception.tabletop.detect`: the table plane, what stands on it, the region nearest
        the image centre); :class:`NoObjectFound` when nothing stands on the table."""
        found = tabletop.detect(depth, K, up=R_w2c @ np.array([0.0, 0.0, 1.0]))
        if found is None:
            raise NoObjectFound("nothing stands on the table in the depth image; move the camera")
        return R_w2c.T @ (found.position_cam - t_w2c), found.box

    def observe(
        self,
        rgb: np.ndarray,
        K: np.ndarray,
        R_w2c: np.ndarray,
        t_w2c: np.ndarray,
        object_position: np.ndarray | None,
        box: np.ndarray | None = None,
        depth: np.ndarray | None = None,
    ) -> dict:
        """What one view says, before any decision: the crop, its embedding, the hypotheses (object,
        R_m2c, similarity), the view's ambiguity and the classifier's posteriors, with the pose.
        Without ``memory`` it depends on the picture and the pose alone. ``object_position`` None:
        found in ``depth (H, W)`` metres (:meth:`locate`), unless a detector gives the box."""
        (obs,) = observe_together([(self, (rgb, K, R_w2c, t_w2c, object_position, box, depth))])
        if isinstance(obs, Exception):
            raise obs
        return obs

    def _place(self, rgb, K, R_w2c, t_w2c, object_position, box, depth) -> dict:
        """A view before any network: where the object is, and its first crop (``rough``: from the
        bounding sphere, to be refined by the hull's box)."""
        if object_position is None:
            if depth is None:
                raise ValueError("give the object's position (world, metres) or a depth image to find it in")
            object_position, found_box = self.locate(np.asarray(depth, np.float32), K, R_w2c, t_w2c)
            box = found_box if box is None and self.detector is None else box
        t_obj = R_w2c @ object_position + t_w2c
        self.last_box = self.first_box(rgb, K, t_obj, box)
        return {
            "rgb": rgb,
            "K": K,
            "t_obj": t_obj,
            "crop": bop.crop_square(rgb, self.last_box, self.size),
            "rough": self.detector is None and box is None,
            "R_c2w": R_w2c.T,
            "R_w2c": R_w2c,
            "centre": -R_w2c.T @ t_w2c,
            "target": np.asarray(object_position, float),
            "fix": axis_correction(t_obj),
        }

    def _encode(self, crops: np.ndarray, net_crops: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Query rows in the codebooks' space and the classifier's posteriors of ``(N, S, S, 3)``
        crops (``net_crops``: the same boxes at the classifier's :attr:`net_size`, when it differs):
        one trunk pass for both when they share it."""
        if self.shared:
            trunk = self.step_encoder.trunk_map(crops)
            z, probs = self.step_encoder.query_rows(trunk), _posteriors_each(self.step_net, trunk)
            return self._query(z), probs
        seen = crops if net_crops is None else net_crops
        probs = np.concatenate([classifier.predict(self.step_net, c[None]) for c in seen])  # one at a time, as _embed
        return self._embed(crops), probs

    def _finish(self, v: dict, z: np.ndarray, probs: np.ndarray) -> dict:
        """What :meth:`observe` says of a placed view whose final crop has embedding ``z (1, D)``."""
        hyps = self.hypotheses(v["crop"], v["t_obj"], z)
        if self.memory:
            self._views.append((z[0], v["R_w2c"], v["fix"]))
            self._pool += [(n, v["R_c2w"] @ R) for n, R, _ in hyps]
            hyps = self.verified_hypotheses(v["R_w2c"])
        keys = ("crop", "R_c2w", "R_w2c", "centre", "target", "fix")
        return {k: v[k] for k in keys} | {
            "z": z[0],
            "hypotheses": hyps,
            "ambiguity": self.view_ambiguity(hyps, v["R_c2w"], v["centre"], v["target"]),
            "probs": probs,
        }

    def step(
        self,
        rgb: np.ndarray,
        K: np.ndarray,
        R_w2c: np.ndarray,
        t_w2c: np.ndarray,
        object_position: np.ndarray | None = None,
        candidates: nbv.Candidates | None = None,
        box: np.ndarray | None = None,
        depth: np.ndarray | None = None,
    ) -> Decision:
        """One observation: ``rgb (H, W, 3)``, intrinsics, world-to-camera pose (m), the object's
        centre in the world (m; None: found in ``depth``, the depth image in metres), and the
        reachable candidate poses for the next view; ``box``: the detector's box in this image if
        it already ran (it is not run again).

        Every argument is checked first (:mod:`aoc_core.active.checks`: one line naming what is wrong). A
        view already seen since :meth:`reset` (the same picture, or a pose within 5 mm and 1 degree
        of one) adds no evidence: the last decision comes back again, with ``repeated=True``."""
        (d,) = step_together([(self, (rgb, K, R_w2c, t_w2c, object_position, candidates, box, depth))])
        if isinstance(d, Exception):
            raise d
        return d

    def _checked(self, rgb, K, R_w2c, t_w2c, object_position, candidates, box, depth) -> tuple:
        """A step's arguments, each checked (one line naming what is wrong)."""
        rgb = checks.image(rgb)
        K = checks.intrinsics(K)
        R_w2c = checks.rotation(R_w2c)
        t_w2c = checks.finite(t_w2c, (3,), "t_w2c", "a 3-vector (metres)")
        if object_position is not None:
            object_position = checks.finite(object_position, (3,), "object_position", "a 3-vector (world, metres)")
            checks.object_in_view(R_w2c @ object_position + t_w2c, K, rgb.shape[:2], self.radius)
        depth = checks.depth_image(depth, rgb)
        if object_position is None and depth is None:
            raise ValueError(
                "object_position: give the object's position (world, metres) or a depth image to find it in"
            )
        box = checks.box(box, rgb.shape[:2])
        return rgb, K, R_w2c, t_w2c, object_position, candidates, box, depth

    def _repeat(self, R_w2c: np.ndarray, t_w2c: np.ndarray, digest: bytes) -> Decision | None:
        """The last decision again when this view was seen since :meth:`reset`, else None."""
        centre = -R_w2c.T @ t_w2c
        if self._last is not None and any(self._same_view(R_w2c, centre, digest, *seen) for seen in self._seen):
            return replace(self._last, repeated=True)
        return None

    @staticmethod
    def _same_view(R, centre, digest, R0, centre0, digest0) -> bool:
        if digest == digest0:
            return True
        angle = np.degrees(np.arccos(np.clip((np.trace(R0.T @ R) - 1) / 2, -1.0, 1.0)))
        return bool(np.linalg.norm(centre - centre0) <= SAME_POSE_M and angle <= SAME_POSE_DEG)

    def decide(self, obs: dict, candidates: nbv.Candidates | None, object_position: np.ndarray) -> Decision:
        """The second half of :meth:`step`: the policy takes in what :meth:`observe` said about the
        new view and decides from every view since :meth:`reset`."""
        tables = self.tables
        self.policy.update(tables, obs)
        choice = self.policy.decide(tables, candidates, np.asarray(object_position, float))
        paper = isinstance(getattr(self.policy, "base", self.policy), policy_module.PaperPolicy)
        d = Decision(
            choice.kind,
            obs["ambiguity"],
            choice.probs,
            hypotheses=obs["hypotheses"],
            expected_ambiguity=choice.score if paper else None,
            expected_gain=None if paper else choice.score,
        )
        if choice.kind == "move":
            d.next_index, d.next_R_w2c, d.next_t_w2c = (
                choice.next_index,
                candidates.R_w2c[choice.next_index],
                candidates.t_w2c[choice.next_index],
            )
        k = int(np.argmax(d.probs))
        d.label, d.confidence = self.names[k], float(d.probs[k])
        return d


# ---------------------------------------------------------------------- several views at once
def observe_together(views: list[tuple[ActiveClassifier, tuple]]) -> list:
    """:meth:`ActiveClassifier.observe` of several views, each ``(classifier, its arguments)``, the
    classifiers forks of one (the same networks and tables, beliefs of their own). The networks run
    once for all of them: one trunk pass over the first crops, one over the final crops. Each
    view's result is the one it gets alone, to the bit (a sample's arithmetic does not depend on
    the batch); a view that cannot be observed gets its exception in its place."""
    if not views:
        return []
    lead = views[0][0]
    if any(c.step_encoder is not lead.step_encoder or c.step_net is not lead.step_net for c, _ in views):
        raise ValueError("observe_together: the classifiers must be forks of one")
    out: list = [None] * len(views)
    placed = []
    with lead._threads():
        for k, (clf, args) in enumerate(views):
            try:
                placed.append((k, clf, clf._place(*args)))
            except Exception as e:  # this view's alone
                out[k] = e
        rough = [(k, clf, v) for k, clf, v in placed if v["rough"]]
        if rough:  # the hull's box under the first crop's best coarse hypothesis
            z = lead._embed(np.stack([v["crop"] for _, _, v in rough]))
            for i, (k, clf, v) in enumerate(rough):
                try:
                    v["crop"] = clf._hull_crop(v["rgb"], v["K"], v["t_obj"], v["crop"], z[i : i + 1])
                except Exception as e:
                    out[k] = e
        placed = [(k, clf, v) for k, clf, v in placed if out[k] is None]
        if placed:
            net_crops = None
            if lead.net_size != lead.size:  # the classifier's finer crop of the same final box
                net_crops = np.stack([bop.crop_square(v["rgb"], clf.last_box, lead.net_size) for _, clf, v in placed])
            z, probs = lead._encode(np.stack([v["crop"] for _, _, v in placed]), net_crops)
            for i, (k, clf, v) in enumerate(placed):
                try:
                    out[k] = clf._finish(v, z[i : i + 1], probs[i])
                except Exception as e:
                    out[k] = e
    return out


def step_together(steps: list[tuple[ActiveClassifier, tuple]]) -> list:
    """:meth:`ActiveClassifier.step` of several classifiers at once, each ``(classifier, (rgb, K,
    R_w2c, t_w2c, object_position, candidates, box, depth))``: what a server does with the
    requests of several robots that wait together. Their views are observed together
    (:func:`observe_together`); each decides alone. Each result is a
    :class:`Decision`, or the exception of that step alone."""
    if len({id(clf) for clf, _ in steps}) < len(steps):
        raise ValueError("step_together: one step per classifier (a classifier's steps follow each other)")
    out: list = [None] * len(steps)
    todo = []
    for k, (clf, args) in enumerate(steps):
        try:
            args = clf._checked(*args)
            digest = picture_digest(args[0])
            out[k] = clf._repeat(args[2], args[3], digest)
            if out[k] is None:
                todo.append((k, clf, args, digest))
        except Exception as e:
            out[k] = e
    seen = observe_together([(clf, args[:5] + args[6:]) for _, clf, args, _ in todo])
    for (k, clf, args, digest), obs in zip(todo, seen):
        if isinstance(obs, Exception):
            out[k] = obs
            continue
        try:
            with clf._threads():
                clf._last = clf.decide(obs, args[5], obs["target"])
            clf._seen.append((args[2], -args[2].T @ args[3], digest))
            out[k] = clf._last
        except Exception as e:
            out[k] = e
    return out
