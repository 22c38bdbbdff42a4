"""The threshold sweep's summary: ``python -m aoc.summary group=<name> [sweep.thresholds=[...]]``.

For every ``split.threshold`` in ``sweep.thresholds`` it finds the ``validate`` artifact of the
current config (by computing its cache key, as a dry run would), and collects the accuracies into
``summary.json`` (``best_threshold``, ``rows`` of ``{threshold, bucket, accuracy, n}``),
``table.md`` and ``accuracy.png`` (accuracy vs training threshold, one curve per test bucket: the
paper's figure). The best threshold is the one most accurate on views with ambiguity < 0.5 (then
on all views). Written to ``<artifacts>/<group>/summary/<key>/`` by the runner of every stage
(:func:`aoc_core.runner.pipeline.run_keyed`): keyed by the split and validate keys of each threshold and
this code.
"""

import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from aoc.app import ROOT, cli
from aoc_core.data import artifacts, metrics, report, store
from aoc_core.runner.pipeline import run_keyed

NAME = "summary"
VERSION = 1
OUTPUTS = ["summary.json", "table.md", "accuracy.png"]  # what the runner checks before it publishes
BEST_BUCKET = "lt_0.5"


def locate_inputs(cfg: DictConfig) -> tuple[dict[str, Path], list[float]]:
    """The split and validate folders of every ``sweep.thresholds`` under ``cfg`` (found by their
    keys, as a dry run finds them), and the thresholds that have no complete validate artifact."""
    from aoc_core.runner.pipeline import run_pipeline

    inputs, missing = {}, []
    for t in cfg.sweep.thresholds:
        c = cfg.copy()
        c.split.threshold = float(t)
        out = {
            o.stage: o
            for o in run_pipeline(c, ROOT / "pipeline.yaml", target="validate", dry_run=True, echo=lambda *a: None)
        }
        if out["validate"].status != "skipped":
            missing.append(float(t))
            continue
        inputs[f"split@{float(t):g}"], inputs[f"validate@{float(t):g}"] = out["split"].path, out["validate"].path
    return inputs, missing


def kept_fractions(split: Path) -> dict[str, float]:
    """The share of each object's rendered views a split artifact keeps for training."""
    out = {}
    for o in artifacts.objects(split):
        g = artifacts.split(split, o["name"])
        out[o["name"]] = g["index"].shape[0] / max(g["ambiguity"].shape[0], 1)
    return out


def collect(inputs: dict[str, Path], thresholds: list[float]) -> tuple[list[dict], dict]:
    rows, found = [], {}
    for t in thresholds:
        validate = inputs[f"validate@{t:g}"]
        m = metrics.read("validate", validate)
        found[t] = {
            "validate": validate.name,
            "path": str(validate),
            "train_fraction": kept_fractions(inputs[f"split@{t:g}"]),
            "one_class_fraction": m.one_class_fraction,
        }
        rows += [{"threshold": t, "bucket": b.bucket, "accuracy": b.accuracy, "n": b.n} for b in m.buckets]
    return rows, found


def best_threshold(rows: list[dict]) -> float:
    acc = lambda t, b: next((r["accuracy"] for r in rows if r["threshold"] == t and r["bucket"] == b), None) or 0.0
    return max(sorted({r["threshold"] for r in rows}), key=lambda t: (acc(t, BEST_BUCKET), acc(t, "all")))


def table(rows: list[dict], found: dict) -> str:
    buckets = list(dict.fromkeys(r["bucket"] for r in rows))
    lines = [
        "| threshold | " + " | ".join(f"{b} (n)" for b in buckets) + " | one class | trained on |",
        "|---" * (len(buckets) + 3) + "|",
    ]
    for t in sorted(found):
        cells = []
        for b in buckets:
            r = next(r for r in rows if r["threshold"] == t and r["bucket"] == b)
            cells.append("n/a" if r["accuracy"] is None else f"{r['accuracy']:.3f} ({r['n']})")
        frac = ", ".join(f"{k} {v:.0%}" for k, v in found[t]["train_fraction"].items())
        lines.append(f"| {t:g} | " + " | ".join(cells) + f" | {found[t]['one_class_fraction']:.2f} | {frac} |")
    return "\n".join(lines) + "\n"


def run(ctx) -> dict:
    thresholds = [float(t) for t in ctx.cfg.thresholds]
    rows, found = collect(ctx.inputs, thresholds)
    best = best_threshold(rows)
    summary = {
        "group": ctx.group,
        "best_threshold": best,
        "best_bucket": BEST_BUCKET,
        "rows": rows,
        "thresholds": {str(t): v for t, v in found.items()},
    }
    store.write_json(ctx.out / "summary.json", summary)
    (ctx.out / "table.md").write_text(table(rows, found))
    report.threshold_figure(rows, ctx.group, best, ctx.out / "accuracy.png")
    print(table(rows, found) + f"\nbest threshold: {best:g} (most accurate on {BEST_BUCKET})")
    return {"best_threshold": best}


@cli
def main(cfg: DictConfig) -> None:
    OmegaConf.set_struct(cfg, False)
    inputs, missing = locate_inputs(cfg)
    if missing:
        print(
            f"error: no validate result for split.threshold={missing} with this config; run "
            f"`make sweep GROUP={cfg.group.name} PRESET=...` first",
            file=sys.stderr,
        )
        sys.exit(1)
    params = {"thresholds": sorted(float(t) for t in cfg.sweep.thresholds), "best_bucket": BEST_BUCKET}
    run_keyed(
        sys.modules[__name__],
        params,
        inputs,
        Path(cfg.artifacts_dir) / cfg.group.name / "summary",
        cfg.group.name,
        progress=cfg.progress,
    )


if __name__ == "__main__":
    main()
