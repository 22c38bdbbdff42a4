"""The config's schema: every value a user may set, checked once before any stage runs.

:func:`check` takes the composed config as plain data (nested dicts and lists) and raises
:class:`ConfigError` with one line naming the key, the allowed values and what was given. Rules
are data (:data:`RULES`), one per dotted key; a key missing from the config is skipped (a stage
that needs it says so), a rule never changes a value.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class ConfigError(ValueError):
    """A config value outside its allowed range; the message names the key."""


@dataclass(frozen=True)
class Number:
    kind: type = float  # int or float
    min: float | None = None
    max: float | None = None
    null: bool = False

    def allowed(self) -> str:
        what = "an integer" if self.kind is int else "a number"
        lo = "" if self.min is None else f" >= {self.min:g}"
        hi = "" if self.max is None else f"{' and' if lo else ''} <= {self.max:g}"
        return what + lo + hi + (" (or null)" if self.null else "")

    def ok(self, v) -> bool:
        if v is None:
            return self.null
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False
        if self.kind is int and not float(v).is_integer():
            return False
        if not math.isfinite(v):
            return False
        return (self.min is None or v >= self.min) and (self.max is None or v <= self.max)


@dataclass(frozen=True)
class OneOf:
    values: tuple

    def allowed(self) -> str:
        return "one of " + ", ".join(map(str, self.values))

    def ok(self, v) -> bool:
        return v in self.values


@dataclass(frozen=True)
class Flag:
    def allowed(self) -> str:
        return "true or false"

    def ok(self, v) -> bool:
        return isinstance(v, bool)


@dataclass(frozen=True)
class Range:
    """A pair ``[low, high]`` of numbers within ``[min, max]`` with low <= high."""

    min: float | None = None
    max: float | None = None

    def allowed(self) -> str:
        return f"a pair [low, high] with low <= high, each in [{self.min}, {self.max}]"

    def ok(self, v) -> bool:
        n = Number(float, self.min, self.max)
        return isinstance(v, list) and len(v) == 2 and all(map(n.ok, v)) and v[0] <= v[1]


@dataclass(frozen=True)
class Numbers:
    """A non-empty list of numbers within ``[min, max]``."""

    min: float | None = None
    max: float | None = None

    def allowed(self) -> str:
        return f"a non-empty list of numbers in [{self.min}, {self.max}]"

    def ok(self, v) -> bool:
        return isinstance(v, list) and len(v) > 0 and all(map(Number(float, self.min, self.max).ok, v))


@dataclass(frozen=True)
class Name:
    """A safe identifier: it becomes a folder name."""

    def allowed(self) -> str:
        return "a name of letters, digits, '_', '-' and '.', starting with a letter or digit (it becomes a folder name)"

    def ok(self, v) -> bool:
        return isinstance(v, str) and bool(NAME_RE.match(v)) and ".." not in v


POS_INT, NONNEG_INT, POS = Number(int, 1), Number(int, 0), Number(float, 1e-12)
FRACTION = Number(float, 0.0, 1.0)

RULES: dict[str, object] = {
    "seed": Number(int, 0, 2**32 - 1),  # what numpy's and torch's generators take
    "workers": POS_INT,
    "group.name": Name(),
    "group.source": OneOf(("procedural", "files")),
    "objects.tex_px": Number(int, 16, 8192),
    "cleanup.merge_fraction": Number(float, 0.0, 0.1),
    "cleanup.min_component_fraction": FRACTION,
    "cleanup.max_faces": Number(int, 4, null=True),
    "render.n_directions": POS_INT,
    "render.n_inplane": POS_INT,
    "render.size": Number(int, 16, 1024),
    "render.crop_scale": Number(float, 1.0, 4.0),
    "render.distance_factor": Number(float, 0.5, 100.0),
    "render.yfov": Number(float, 0.01, 3.0),
    "render.full_px": Number(int, 16, 8192),
    "render.light_intensity": Number(float, 0.0),
    "render.ambient": FRACTION,
    "render.chunk": POS_INT,
    "aae.latent": POS_INT,
    "aae.lr": POS,
    "aae.batch_size": POS_INT,
    "aae.max_steps": POS_INT,
    "aae.checkpoint_every": POS_INT,
    "aae.bootstrap_ratio": Number(float, 1.0),
    "aae.light_variants": POS_INT,
    "aae.light_intensity": Range(0.0, None),
    "aae.light_max_tilt_deg": Number(float, 0.0, 90.0),
    "aae.backgrounds": OneOf(("skimage", "procedural", "mixed", "folder")),
    "codebook.n_directions": POS_INT,
    "codebook.n_inplane": POS_INT,
    "codebook.n_heldout": NONNEG_INT,
    "codebook.chunk": POS_INT,
    "rank.n_directions": POS_INT,
    "rank.steps": NONNEG_INT,
    "rank.points": Number(int, 2),
    "rank.radius": POS,
    "rank.shrink": Number(float, 1.0),
    "rank.starts": POS_INT,
    "rank.early_stop": Number(float, 0.0),
    "rank.normalize": OneOf(("linear", "rank")),
    "rank.smooth_k": NONNEG_INT,
    "rank.chunk": POS_INT,
    "split.threshold": Number(float, 0.0, 1.0),
    "classifier.arch": OneOf(("resnet18", "mobilenet")),
    "classifier.mobilenet.frozen": NONNEG_INT,
    "classifier.mobilenet.input_px": Number(int, 32),
    "group_input_px": Number(int, 16, null=True),
    "classifier.view_px": Number(int, 16, 1024, null=True),
    "classifier.twins": Flag(),
    "classifier.lr": POS,
    "classifier.weight_decay": Number(float, 0.0),
    "classifier.batch_size": POS_INT,
    "classifier.max_steps": POS_INT,
    "classifier.checkpoint_every": POS_INT,
    "classifier.val_fraction": Number(float, 0.0, 0.9),
    "classifier.light_variants": POS_INT,
    "validate.crop": OneOf(("pose", "mask")),
    "active.policy": OneOf(("paper", "belief")),
    "active.evidence": OneOf(("joint", "classifier", "weighted")),
    "active.plan": OneOf(("posterior", "top_k", "mixture", "tempered")),
    "active.plan_temperature": POS,
    "active.threshold": FRACTION,
    "active.confidence": FRACTION,
    "active.min_gain": Number(float, 0.0),
    "active.classifier_weight": Number(float, 0.0),
    "active.top_k": POS_INT,
    "active.spread_deg": Number(float, 0.0, 180.0),
    "active.box_pass": OneOf(("fine", "coarse")),
    "active.codebook_refine": Number(int, 0, null=True),
    "active.aggregate": OneOf(("mean", "max")),
    "active.motion_cost": Number(float, 0.0),
    "active.max_moves": NONNEG_INT,
    "active.candidates.radius_m": POS,
    "active.candidates.azimuths": POS_INT,
    "active.candidates.elevations_deg": Numbers(-90.0, 90.0),
    "record.trajectories.classification.azimuths": POS_INT,
    "record.trajectories.classification.elevations_deg": Numbers(-90.0, 90.0),
    "record.trajectories.classification.radius_m": POS,
    "record.trajectories.active.azimuths": POS_INT,
    "record.trajectories.active.elevations_deg": Numbers(-90.0, 90.0),
    "record.trajectories.active.radius_m": POS,
    "active.robot.kind": OneOf(("panda", "workspace", "urdf")),
    "encoder.kind": OneOf(("aae", "mobilenet")),
    "active.robot.restarts": POS_INT,
    "active.robot.rolls": POS_INT,
    "active.online.trials": POS_INT,
    "active.offline.random_runs": NONNEG_INT,
    "record.placements": POS_INT,
    "record.offset_m": Number(float, 0.0),
    "record.mesh": OneOf(("source", "clean")),
    "record.table_texture": OneOf(("skimage", "procedural", "mixed")),
    "record.distractors": NONNEG_INT,
    "record.renderer": OneOf(("pyrender", "mitsuba")),
    "record.mitsuba.spp": POS_INT,
    "record.mitsuba.max_depth": POS_INT,
    "record.mitsuba.variant": OneOf(("auto", "llvm_ad_rgb", "scalar_rgb")),
    "record.camera.width": Number(int, 16, 8192),
    "record.camera.height": Number(int, 16, 8192),
    "record.camera.fx": POS,
    "record.camera.fy": POS,
    "record.noise_std": Number(float, 0.0, 1.0),
    "record.blur_sigma": Number(float, 0.0),
    "serve.port": Number(int, 1, 65535),
    "serve.max_message_mb": Number(float, 0.1, 1024.0),
    "serve.workers": Number(int, 1, 256, null=True),
    "serve.sessions": Number(int, 1, 1024),
    "serve.batch_wait_ms": Number(float, 0.0, 1000.0),
}

_MISSING = object()
LOOPBACK = ("127.0.0.1", "localhost", "::1")  # serve.host values that need no api_key


def _get(cfg: dict, dotted: str):
    node = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def check(cfg: dict) -> None:
    """Raise :class:`ConfigError` for the first value that breaks its rule, or for an object name
    that is not a safe identifier."""
    for key, rule in RULES.items():
        v = _get(cfg, key)
        if v is not _MISSING and not rule.ok(v):
            raise ConfigError(f"{key}: must be {rule.allowed()}, got {v!r}")
    group = cfg.get("group") or {}
    names = (
        group.get("variants")
        if group.get("source") == "procedural"
        else [o.get("name") if isinstance(o, dict) else o for o in group.get("objects") or []]
    )
    for i, name in enumerate(names or []):
        if not Name().ok(name):
            where = "group.variants" if group.get("source") == "procedural" else "group.objects"
            raise ConfigError(f"{where}[{i}]: object name must be {Name().allowed()}, got {name!r}")
    robot = (cfg.get("active") or {}).get("robot") or {}
    if robot.get("kind") == "urdf":
        for key in ("urdf", "ee_link"):
            if not isinstance(robot.get(key), str) or not robot.get(key):
                raise ConfigError(
                    f"active.robot.{key}: kind=urdf needs it (a {'file' if key == 'urdf' else 'link name'})"
                )
    serve = cfg.get("serve") or {}
    if serve.get("host") not in (None, *LOOPBACK) and not serve.get("api_key"):
        raise ConfigError(
            f"serve.host: {serve.get('host')} lets other machines in; give an api_key (AOC_API_KEY=...), "
            "or keep 127.0.0.1"
        )
    if group.get("source") == "files":
        units = OneOf(("m", "cm", "mm", "auto"))
        for i, o in enumerate(group.get("objects") or []):
            if isinstance(o, dict) and not units.ok(o.get("units", "auto")):
                raise ConfigError(f"group.objects[{i}].units: must be {units.allowed()}, got {o.get('units')!r}")
