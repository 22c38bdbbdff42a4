"""One HTML page per group: ``python -m aoc.report group=<name> preset=<name>`` (``make report``).

Collects the pictures and figures of the group's current config (the artifacts its cache keys
point to; nothing is run) into ``<artifacts>/<group>/report/``: ``index.html`` plus the images
beside it (no network needed), and ``<artifacts>/index.html`` listing every group's page.
A section whose stage has not run says so and names the make target.
"""

import dataclasses
import html
import json
import shutil
import sys
import tempfile
from pathlib import Path
from urllib.parse import quote

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from aoc.app import cli, locate
from aoc_core.data import metrics
from aoc_core.perception import encoders

SECTIONS = [  # (id, title, stage, pictures, what to run)
    ("objects", "Objects and sample views", "render", ["sheet.png"], "render"),
    ("ranking", "Ambiguity ranking", "rank", ["ambiguity.png", "pairs_*.png"], "rank"),
    ("ground-truth", "Ground-truth check", "rank", [], "rank"),
    ("comparison", "Other similarity metrics", "compare", ["compare.png"], "compare"),
    ("encoder", "View encoder", "encoder", ["reconstructions.png"], "encoder"),
    ("recordings", "Recorded frames", "record", ["frames.png", "renderers.png"], "record"),
    ("validation", "Classifier on the recordings", "validate", ["crops.png", "confusion.png"], "validate"),
    ("sweep", "Accuracy vs training threshold", None, [], "sweep"),
    ("active", "Active classification", "active", ["moves.png", "offline.png", "trial.png"], "active"),
    ("timings", "Stage timings", None, [], "all"),
]


def _table(rows: list[list], head: list[str]) -> str:
    cell = lambda v: html.escape(f"{v:.3f}" if isinstance(v, float) else str(v))
    return (
        "<table><tr>"
        + "".join(f"<th>{html.escape(h)}</th>" for h in head)
        + "</tr>"
        + "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>" for r in rows)
        + "</table>"
    )


def section_body(sid, folder, out: Path, cfg) -> str:
    """The HTML of one section whose stage has run (pictures copied next to the page)."""
    parts = []
    if sid == "encoder":  # which encoder ran, and its settings (an AAE also shows its reconstructions)
        spec = encoders.spec_of(folder)
        parts.append(_table([[k, spec[k]] for k in spec], ["encoder", str(spec["kind"])]))
    if sid == "ground-truth":
        m = metrics.read("rank", folder)
        keys = [
            "spearman_gt",
            "mean_ambiguity_nondiscriminative",
            "mean_ambiguity_discriminative",
            "orientation_median_error_deg",
        ]
        rows = [[o] + [getattr(r, k) for k in keys] for o, r in m.objects.items()]
        rows.append(["group_mean"] + [getattr(m.group_mean, k) for k in keys])
        parts.append(_table(rows, ["object"] + keys))
    if sid == "comparison":
        m = metrics.read("compare", folder)
        rows = [
            [o, k, v.spearman_vs_ambiguity, v.spearman_vs_ground_truth]
            for o, per in m.objects.items()
            for k, v in per.items()
        ]
        parts.append(_table(rows, ["object", "metric", "Spearman vs ambiguity", "Spearman vs ground truth"]))
    if sid == "validation":
        m = metrics.read("validate", folder)
        parts.append(_table([[b.bucket, b.accuracy, b.n] for b in m.buckets], ["test views", "accuracy", "n"]))
    if sid == "active":
        m = metrics.read("active", folder)
        online = ["policy", "n_trials"] + [f.name for f in dataclasses.fields(m) if f.name.startswith("online")]
        parts.append(_table([[k, getattr(m, k)] for k in online], ["online", "value"]))
        parts.append(
            _table(
                [
                    [
                        n,
                        p.online_accuracy,
                        p.mean_moves,
                        p.ece,
                        p.nll,
                        " / ".join(f"{v:.3f}" for v in p.accuracy_vs_moves),
                    ]
                    for n, p in m.policies.items()
                ],
                ["policy (same trials)", "online accuracy", "mean moves", "ECE", "NLL", "accuracy after 0/1/2/3 moves"],
            )
        )
        parts.append(
            _table(
                [["NBV"] + m.offline_nbv_success, ["random"] + m.offline_random_success],
                ["offline success", "0 moves", "1", "2", "3"],
            )
        )
    return "\n".join(parts)


def _swap_in(tmp: Path, out: Path) -> None:
    """Put the finished folder ``tmp`` where ``out`` is; the old page goes only once the new one is complete."""
    for _ in range(10):  # another build may put its own page back in between
        old = Path(tempfile.mkdtemp(prefix=".report.old.", dir=out.parent))
        try:
            out.rename(old / "report")
        except FileNotFoundError:
            pass
        try:
            tmp.rename(out)
            return
        except OSError:  # out reappeared (another build finished first): go round again
            continue
        finally:
            shutil.rmtree(old, ignore_errors=True)
    raise RuntimeError(f"could not replace {out}: other report builds keep writing it")


def build(cfg: DictConfig, preset: str) -> Path:
    group = cfg.group.name
    paths = locate(cfg, "all")  # the artifacts of this config, ARGS included
    out = Path(cfg.artifacts_dir) / group / "report"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".report.", dir=out.parent))  # one per build: two builds at once do not mix
    body = []
    for sid, title, stage, pictures, target in SECTIONS:
        body.append(f'<section id="{sid}"><h2>{html.escape(title)}</h2>')
        folder, done = paths.get(stage, (None, False)) if stage else (None, True)
        if sid == "sweep":
            found = sorted(
                (Path(cfg.artifacts_dir) / group / "summary").glob("*/summary.json"), key=lambda p: p.stat().st_mtime
            )
            done, folder = bool(found), found[-1].parent if found else None
            if done:
                shutil.copyfile(folder / "accuracy.png", tmp / "sweep_accuracy.png")
                s = json.loads((folder / "summary.json").read_text())
                body.append(
                    '<img src="sweep_accuracy.png" alt="accuracy vs threshold">'
                    f"<p>best threshold: {s['best_threshold']}</p>"
                )
                rows = sorted({(r["threshold"], r["bucket"], r["accuracy"], r["n"]) for r in s["rows"]})
                body.append(_table([list(r) for r in rows], ["threshold", "bucket", "accuracy", "n"]))
        elif sid == "timings":
            rows = []
            for st, (p, ok) in paths.items():
                if ok:
                    rows.append([st, json.loads((p / "manifest.json").read_text())["wall_s"], p.name])
            body.append(_table(rows, ["stage", "wall s", "key"]) if rows else "")
            done = bool(rows)
        elif done:
            for pattern in pictures:
                for pic in sorted(folder.glob(pattern)):
                    name = f"{stage}_{pic.name}"
                    shutil.copyfile(pic, tmp / name)
                    body.append(
                        f'<figure><img src="{name}" alt="{html.escape(pic.name)}">'
                        f"<figcaption>{html.escape(pic.name)}</figcaption></figure>"
                    )
            body.append(section_body(sid, folder, tmp, cfg))
        if not done:
            body.append(f'<p class="missing">not run yet: <code>make {target} GROUP={group}</code></p>')
        body.append("</section>")
    style = (
        "body{font-family:sans-serif;max-width:1200px;margin:auto}img{max-width:100%}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:2px 6px}.missing{color:#a00}"
    )
    check = (
        "<script>window.addEventListener('load',()=>{const i=[...document.images];document.body.setAttribute("
        "'data-images-loaded',i.filter(x=>x.complete&&x.naturalWidth>0).length+'/'+i.length)})</script>"
    )
    page = (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(group)}</title>"
        f"<style>{style}</style>{check}</head>"
        f"<body><h1>Group {html.escape(group)} (preset {html.escape(preset)})</h1>" + "\n".join(body) + "</body></html>"
    )
    (tmp / "index.html").write_text(page)
    _swap_in(tmp, out)
    groups = sorted(p.parent.parent.name for p in Path(cfg.artifacts_dir).glob("*/report/index.html"))
    (Path(cfg.artifacts_dir) / "index.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>groups</title></head><body><h1>Groups</h1><ul>"
        # a folder name on a shared ARTIFACTS is anyone's text: quoted in the link, escaped in the page
        + "".join(f'<li><a href="{html.escape(quote(g))}/report/index.html">{html.escape(g)}</a></li>' for g in groups)
        + "</ul></body></html>"
    )
    return out / "index.html"


@cli
def main(cfg: DictConfig) -> None:
    try:
        page = build(cfg, HydraConfig.get().runtime.choices["preset"])
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    print(f"report: {page}")


if __name__ == "__main__":
    main()
