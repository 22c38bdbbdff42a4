"""The threshold sweep's summary: ``python -m aoc.summary group=<name> [sweep.thresholds=[...]]``.

For every ``split.threshold`` in ``sweep.thresholds`` it finds the ``validate`` artifact of the
current config (by computing its cache key, as a dry run would), and collects the accuracies into
``summary.json`` (``best_threshold``, ``rows`` of ``{threshold, bucket, accuracy, n}``),
``table.md`` and ``accuracy.png`` (accuracy vs training threshold, one curve per test bucket: the
paper's figure). The best threshold is the one most accurate on views with ambiguity < 0.5 (then
on all views). Written to ``<artifacts>/<group>/summary/<key>/``, keyed by the validate keys.
"""

import json
import sys
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from aoc_core import report, store
from aoc.app import ROOT, cli

BEST_BUCKET = "lt_0.5"


def collect(cfg: DictConfig) -> tuple[list[dict], dict, list[float]]:
    from aoc_core.pipeline import run_pipeline

    rows, found, missing = [], {}, []
    for t in cfg.sweep.thresholds:
        c = cfg.copy()
        c.split.threshold = float(t)
        out = {o.stage: o for o in run_pipeline(c, ROOT / "pipeline.yaml", target="validate", dry_run=True, echo=lambda *a: None)}
        if out["validate"].status != "skipped":
            missing.append(float(t))
            continue
        metrics = json.loads((out["validate"].path / "metrics.json").read_text())
        kept = store.read_manifest(out["split"].path)["summary"]["views"]
        found[float(t)] = {"validate": out["validate"].key, "path": str(out["validate"].path),
                           "train_fraction": {k: v["fraction"] for k, v in kept.items()},
                           "one_class_fraction": metrics["one_class_fraction"]}
        rows += [{"threshold": float(t), "bucket": b["bucket"], "accuracy": b["accuracy"], "n": b["n"]} for b in metrics["buckets"]]
    return rows, found, missing


def best_threshold(rows: list[dict]) -> float:
    acc = lambda t, b: next((r["accuracy"] for r in rows if r["threshold"] == t and r["bucket"] == b), None) or 0.0
    return max(sorted({r["threshold"] for r in rows}), key=lambda t: (acc(t, BEST_BUCKET), acc(t, "all")))


def table(rows: list[dict], found: dict) -> str:
    buckets = list(dict.fromkeys(r["bucket"] for r in rows))
    lines = ["| threshold | " + " | ".join(f"{b} (n)" for b in buckets) + " | one class | trained on |",
             "|---" * (len(buckets) + 3) + "|"]
    for t in sorted(found):
        cells = []
        for b in buckets:
            r = next(r for r in rows if r["threshold"] == t and r["bucket"] == b)
            cells.append("n/a" if r["accuracy"] is None else f"{r['accuracy']:.3f} ({r['n']})")
        frac = ", ".join(f"{k} {v:.0%}" for k, v in found[t]["train_fraction"].items())
        lines.append(f"| {t:g} | " + " | ".join(cells) + f" | {found[t]['one_class_fraction']:.2f} | {frac} |")
    return "\n".join(lines) + "\n"


@cli
def main(cfg: DictConfig) -> None:
    OmegaConf.set_struct(cfg, False)
    rows, found, missing = collect(cfg)
    if missing:
        print(f"error: no validate result for split.threshold={missing} with this config; run "
              f"`make sweep GROUP={cfg.group.name} PRESET=...` first", file=sys.stderr)
        sys.exit(1)
    best = best_threshold(rows)
    key = store.digest(sorted(v["validate"] for v in found.values()))[:16]
    final = Path(cfg.artifacts_dir) / cfg.group.name / "summary" / key
    tmp = store.temporary_folder(final)
    summary = {"group": cfg.group.name, "best_threshold": best, "best_bucket": BEST_BUCKET, "rows": rows,
               "thresholds": {str(t): v for t, v in found.items()}}
    store.write_json(tmp / "summary.json", summary)
    (tmp / "table.md").write_text(table(rows, found))
    report.threshold_figure(rows, cfg.group.name, best, tmp / "accuracy.png")
    store.publish(tmp, final, {"stage": "summary", "group": cfg.group.name, "key": key, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                               "inputs": {str(t): v["validate"] for t, v in found.items()}})
    print(table(rows, found) + f"\nbest threshold: {best:g} (most accurate on {BEST_BUCKET})\n{final}")


if __name__ == "__main__":
    main()
