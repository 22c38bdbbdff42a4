"""The guard: rebuild the tiny pipeline of two groups and diff its figures against a committed file.

``python -m aoc.reference [--write] [--groups foodboxes,bottles] [--artifacts DIR]``

It runs every stage of each group at the ``tiny`` preset (cached: only what the code or config
changed is computed again), reads every number of the metrics files (rank, validate, active,
compare), and compares them with ``docs/reference-tiny.json``. It prints the figures that
changed, as ``dvc metrics diff`` does (figure, reference, now, change), and exits 1 when one moved
past its tolerance, appeared or vanished. ``--write`` (``make reference``) rewrites the file on
purpose, after a change that is meant to move the figures.

Seeded runs on one machine give the same figures to the bit for any number of workers, but not
for any number of torch threads (the active stage's calibration figures move in the 4th decimal),
so the guard builds with one thread, as the test processes do, and shares their artifacts. The
tolerance is tight; another library build can move the last digits of a float, which is what it
absorbs.

Another kind of CPU (other vector instructions: the reference file names the one it was written
on) moves more: the frozen encoder's floats differ in their last digits, a near-tie among the tiny
codebook's entries then goes the other way, and the active stage's closed-loop figures move. There
an active figure may move by :data:`OTHER_CPU` or by one of its ``n_trials`` online trials; every
other stage's figure is held to the tight tolerance.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import sys
from pathlib import Path

from aoc.app import PIPELINE, ROOT, compose, locate
from aoc_core.data import store

REFERENCE = ROOT / "docs" / "reference-tiny.json"
STAGES = ("rank", "validate", "active", "compare")  # the stages that write metrics.json
TOLERANCE = 1e-6  # absolute, on every number; counts and strings must be equal
GROUPS = ("foodboxes", "bottles")
OTHER_CPU = 0.01  # how far an active figure may move on another kind of CPU (measured: 0.0053, one trial)


def machine() -> str:
    """The kind of CPU the figures were computed on: its architecture, torch's vector kernels and a
    digest of its instruction flags (a virtual machine's model name says little)."""
    import torch

    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = " ".join(sorted(line.split(":", 1)[1].split()))
                break
    except OSError:
        pass
    digest = hashlib.sha256(flags.encode()).hexdigest()[:12]
    return f"{platform.machine()} {torch.backends.cpu.get_cpu_capability()} {digest}"


def other_cpu_moves(row: tuple, now: dict) -> bool:
    """Whether a differing row is what another kind of CPU moves: an active-stage number within
    :data:`OTHER_CPU`, or moved by exactly one of the group's online trials."""
    name, a, b, _ = row
    group, stage = name.split("/")[:2]
    if stage != "active" or not (_number(a) and _number(b)) or (isinstance(a, int) and isinstance(b, int)):
        return False
    if not (math.isfinite(a) and math.isfinite(b)):
        return False
    trials = now.get(f"{group}/active/n_trials")
    one_trial = isinstance(trials, int) and trials > 0 and math.isclose(abs(b - a) * trials, 1.0, abs_tol=1e-9)
    return abs(b - a) <= OTHER_CPU or one_trial


def flatten(obj, prefix: str = "") -> dict[str, float | int | str | bool | None]:
    """Every leaf of a metrics file by its path: ``{"accuracy.lt_0.5": 0.9, "offline.nbv[1]": 0.8}``."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            out |= flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(obj, list):
        out = {}
        for i, v in enumerate(obj):
            out |= flatten(v, f"{prefix}[{i}]")
        return out
    return {prefix: obj}


def figures(artifacts: Path, groups, preset: str = "tiny") -> dict[str, object]:
    """``group/stage/path -> value`` of every complete metrics file of each group's current config.
    Paths (where a split or a weights file was read from) say where, not what was measured: left out."""
    out = {}
    for group in groups:
        cfg = compose(group, preset, [f"artifacts_dir={artifacts}"])
        for stage, (folder, done) in locate(cfg, "all").items():
            if stage in STAGES and done:
                metrics = store.read_verified_json(folder, "metrics.json")
                out |= {f"{group}/{stage}/{k}": v for k, v in flatten(metrics).items() if not _is_path(v)}
    return out


def _is_path(v) -> bool:
    return isinstance(v, str) and ("/" in v or "\\" in v)


def diff(reference: dict, now: dict, tolerance: float = TOLERANCE) -> list[tuple[str, object, object, str]]:
    """``(figure, reference, now, change)`` of every figure that differs past ``tolerance``, is new or is gone."""
    rows = []
    for name in sorted(set(reference) | set(now)):
        a, b = reference.get(name, "missing"), now.get(name, "missing")
        if _same(a, b, tolerance):
            continue
        change = (
            f"{b - a:+.6g}"
            if _number(a) and _number(b)
            else ("new" if a == "missing" else "gone" if b == "missing" else "differs")
        )
        rows.append((name, a, b, change))
    return rows


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _same(a, b, tolerance: float) -> bool:
    if _number(a) and _number(b):
        if isinstance(a, int) and isinstance(b, int):
            return a == b
        if not (math.isfinite(a) and math.isfinite(b)):
            return str(a) == str(b)
        return abs(a - b) <= tolerance
    return a == b


def table(rows: list[tuple]) -> str:
    """The rows as aligned columns under a header."""
    shown = [("figure", "reference", "now", "change"), *((n, _show(a), _show(b), c) for n, a, b, c in rows)]
    widths = [max(len(r[i]) for r in shown) for i in range(4)]
    return "\n".join("  ".join(f"{c:<{w}}" for c, w in zip(r, widths)).rstrip() for r in shown)


def _show(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def build(artifacts: Path, groups, preset: str = "tiny", echo=print) -> None:
    """Every stage of each group (cached)."""
    from aoc_core.runner.pipeline import run_pipeline

    for group in groups:
        cfg = compose(group, preset, [f"artifacts_dir={artifacts}"])
        run_pipeline(cfg, PIPELINE, target="all", progress=False, trainer=dict(cfg.trainer), echo=echo)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m aoc.reference", description=__doc__.split("\n\n")[0])
    p.add_argument("--artifacts", type=Path, default=ROOT / ".cache" / "tiny-artifacts")
    p.add_argument("--groups", default=",".join(GROUPS))
    p.add_argument("--reference", type=Path, default=REFERENCE)
    p.add_argument("--write", action="store_true", help="rewrite the reference file from the figures now")
    p.add_argument("--no-build", action="store_true", help="read the artifacts that exist; run nothing")
    a = p.parse_args(argv)
    groups = [g for g in a.groups.split(",") if g]
    from aoc_core.runner.pipeline import UserError

    try:
        if not a.no_build:
            import torch

            torch.set_num_threads(1)  # the figures of any machine, whatever its cores (see above)
            build(a.artifacts, groups)
        now = figures(a.artifacts, groups)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if a.write:
        a.reference.parent.mkdir(parents=True, exist_ok=True)
        doc = {"preset": "tiny", "groups": groups, "tolerance": TOLERANCE, "machine": machine(), "figures": now}
        store.write_json(a.reference, doc)
        print(f"wrote {len(now)} figures of {', '.join(groups)} to {a.reference}")
        return 0
    if not a.reference.is_file():
        print(f"error: no reference file {a.reference}; write one with `make reference`", file=sys.stderr)
        return 1
    ref = json.loads(a.reference.read_text())
    known = {k: v for k, v in ref["figures"].items() if k.split("/", 1)[0] in groups}
    rows = diff(known, now, float(ref.get("tolerance", TOLERANCE)))
    here, there = machine(), ref.get("machine")
    other = here != there
    failed = [r for r in rows if not (other and other_cpu_moves(r, now))]
    if rows:
        print(table(rows))
    if failed:
        print(
            f"{len(failed)} of {len(known)} figures of {', '.join(groups)} differ from {a.reference.name} "
            f"(tolerance {ref.get('tolerance', TOLERANCE):g}"
            + (f"; active figures {OTHER_CPU:g} or one trial, as this CPU is another kind" if other else "")
            + "); if the change is meant, run `make reference`"
        )
        return 1
    print(f"{len(now)} figures of {', '.join(groups)} (tiny preset) match {a.reference.name}")
    if rows:
        print(
            f"  {len(rows)} of them, active figures, within {OTHER_CPU:g} or one trial, as another kind of CPU "
            f"moves them: the reference was written on {there or 'a CPU it does not name'}, this is {here}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
