"""The metrics each stage writes (its ``metrics.json``), typed: one schema per stage, the one
thing the tools read (``make results``, ``make report``, ``make sweep``).

:func:`read` gives the stage's schema object, or a :class:`MetricsError` naming the file and the
field when the file is not what this version writes (rerun the stage: ``make <stage>``). Fields
a stage writes beyond these are left in the file and out of the object.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

from aoc_core.data import store

FILE = "metrics.json"


class MetricsError(ValueError):
    pass


def _build(cls, d: dict, where: str):
    """``cls`` from the dict ``d``: a field without a default must be there."""
    if not isinstance(d, dict):
        raise MetricsError(f"{where}: expected an object, got {type(d).__name__}")
    need = [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]
    missing = [n for n in need if n not in d]
    if missing:
        raise MetricsError(f"{where}: no {', '.join(missing)}; written by another version? rerun the stage")
    return cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})


# ---------------------------------------------------------------------------- rank
@dataclass(frozen=True)
class RankOfObject:
    """How one object's ranking agrees with its difference mask, and what the search cost."""

    spearman_gt: float
    mean_ambiguity_nondiscriminative: float
    mean_ambiguity_discriminative: float
    orientation_median_error_deg: float
    mean_renders_per_view: float | None = None
    mean_raw_similarity: float | None = None


@dataclass(frozen=True)
class GroupMean:
    spearman_gt: float
    mean_ambiguity_nondiscriminative: float
    mean_ambiguity_discriminative: float
    orientation_median_error_deg: float


@dataclass(frozen=True)
class Rank:
    objects: dict[str, RankOfObject]
    group_mean: GroupMean

    @classmethod
    def from_dict(cls, d: dict, where: str = FILE) -> Rank:
        objs = {k: _build(RankOfObject, v, f"{where}: {k}") for k, v in d.items() if k != "group_mean"}
        return cls(objs, _build(GroupMean, d.get("group_mean"), f"{where}: group_mean"))


# ---------------------------------------------------------------------------- validate
@dataclass(frozen=True)
class Bucket:
    bucket: str  # "lt_0.25" ... "all"
    n: int
    accuracy: float | None
    confusion: list


@dataclass(frozen=True)
class Validate:
    classes: list[str]
    buckets: list[Bucket]
    accuracy: dict[str, float | None]  # by bucket
    n: dict[str, int]
    one_class_fraction: float
    per_class_accuracy: dict[str, float | None] = field(default_factory=dict)
    prediction_share: dict[str, float] = field(default_factory=dict)
    split: str | None = None
    crop: str | None = None
    detector: dict | None = None  # the RGB-D detector's check, when it ran

    @classmethod
    def from_dict(cls, d: dict, where: str = FILE) -> Validate:
        v = _build(cls, d, where)
        buckets = [_build(Bucket, b, f"{where}: buckets[{i}]") for i, b in enumerate(v.buckets)]
        return cls(**{**v.__dict__, "buckets": buckets})


# ---------------------------------------------------------------------------- active
@dataclass(frozen=True)
class PolicyRun:
    """One way to decide over the online trials (the same trials for every one)."""

    online_accuracy: float
    mean_moves: float
    ece: float
    nll: float
    accuracy_vs_moves: list[float]
    mean_path_length_m: float | None = None


@dataclass(frozen=True)
class Offline:
    """The replay of the recorded circles: success rates by stop threshold (paper) and by moves."""

    thresholds: list[float]
    extra_moves: list[int]
    starts: int
    nbv: list[list[float]]
    random: list[list[float]]
    starts_reachable: int
    policies: dict[str, dict[str, list[float]]]  # name -> nbv / random / best_view (+ _reachable) by moves
    random_runs: int | None = None
    paper_fused: list[float] | None = None


@dataclass(frozen=True)
class Active:
    policy: str
    threshold: float
    n_trials: int
    online_accuracy: float
    online_mean_moves: float
    online_random_accuracy: float
    online_nomove_accuracy: float
    online_fused_accuracy: float
    offline_nbv_success: list[float]
    offline_random_success: list[float]
    offline_best_view_success: list[float]
    offline_reachable: dict  # nbv / random / best_view by moves, and the starts
    offline: Offline
    policies: dict[str, PolicyRun]
    online_detected_accuracy: float | None = None
    online_reachable_unambiguous: float | None = None
    online_accuracy_reachable: float | None = None
    online_mean_path_length_m: float | None = None
    online_random_mean_moves: float | None = None
    online_best_accuracy: float | None = None  # the truly least ambiguous candidate next
    offline_fused_success: float | None = None

    @classmethod
    def from_dict(cls, d: dict, where: str = FILE) -> Active:
        a = _build(cls, d, where)
        pols = {k: _build(PolicyRun, v, f"{where}: policies.{k}") for k, v in a.policies.items()}
        return cls(**{**a.__dict__, "offline": _build(Offline, a.offline, f"{where}: offline"), "policies": pols})


# ---------------------------------------------------------------------------- compare
@dataclass(frozen=True)
class Agreement:
    """Spearman of one metric's similarity with the ambiguity, and with the difference masks."""

    spearman_vs_ambiguity: float
    spearman_vs_ground_truth: float


@dataclass(frozen=True)
class Compare:
    objects: dict[str, dict[str, Agreement]]  # object -> metric (encoder, mse, sift, cnn) -> agreement
    light_stability: dict[str, dict[str, float]]  # object -> light intensity -> Spearman
    cnn_weights: str | None = None

    @classmethod
    def from_dict(cls, d: dict, where: str = FILE) -> Compare:
        objs, light = {}, {}
        for name, per in d.items():
            if name == "cnn_weights":
                continue
            light[name] = per.get("light_stability_spearman", {})
            objs[name] = {
                k: _build(Agreement, v, f"{where}: {name}.{k}")
                for k, v in per.items()
                if k != "light_stability_spearman"
            }
        return cls(objs, light, d.get("cnn_weights"))


SCHEMAS = {"rank": Rank, "validate": Validate, "active": Active, "compare": Compare}


def read(stage: str, folder: Path):
    """The typed metrics of a complete ``stage`` artifact in ``folder`` (its sha256 checked)."""
    if stage not in SCHEMAS:
        raise MetricsError(f"stage {stage!r} writes no metrics file; these do: {', '.join(SCHEMAS)}")
    return SCHEMAS[stage].from_dict(store.read_verified_json(Path(folder), FILE), f"{Path(folder) / FILE}")
