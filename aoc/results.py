"""The measured tables, from the artifacts: ``make results [GROUPS=a,b] [PRESET=cpu] [ARGS='...']``.

For every group it finds the artifacts of the current config (by their cache keys, as a dry run
would; nothing is run) and reads the metrics files of the complete ones: the ranking
(``rank/metrics.json``), the classifier on the recordings (``validate/metrics.json``), active
classification (``active/metrics.json``) and the metric comparison (``compare/metrics.json``).
Each row names the config (preset and overrides), the encoder, the source revision the artifact
was computed from and when. Rows are kept in ``docs/results.json`` (one per group, stage and
config, replaced when measured again) and written out as ``docs/results.md``, so every figure
in it can be traced to an artifact and remade by the command in its row. Two tables are also
written into docs pages, between their markers (:data:`BLOCKS`, :data:`BLOCK_PAGES`): the
gap between the rasterised and the path-traced recordings of the same config
(``docs/recordings.md``), and the ranking by each encoder (``docs/encoder.md``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from omegaconf import DictConfig

from aoc.app import ROOT, cli, locate
from aoc_core.data import metrics, store

DOCS = ROOT / "docs"
DOCS_ENV = "AOC_RESULTS_DIR"  # where results.json/.md go instead of docs/ (tests)
# overrides that say what to run or where, not what is computed: never part of a row's config
NOT_CONFIG = {
    "group",
    "groups",
    "preset",
    "artifacts_dir",
    "workers",
    "progress",
    "gl_platform",
    "target",
    "dry_run",
    "force",
}


def _object_mean(metric: str):
    """The mean over objects of one metric's Spearman with the ambiguity (the compare stage's)."""

    def get(m: metrics.Compare):
        vals = [per[metric].spearman_vs_ambiguity for per in m.objects.values() if metric in per]
        return float(sum(vals) / len(vals)) if vals else None

    return get


def _gap_at_one_move(m: metrics.Active, name: str) -> float | None:
    """How much policy ``name``'s next view beats a random next view (its own evidence and stop
    rule) after one move on the recorded circles (the active stage's ``offline.policies``)."""
    p = m.offline.policies.get(name)
    return p["nbv"][1] - p["random"][1] if p and len(p.get("nbv", [])) > 1 else None


def _oracle_share(m: metrics.Active, name: str) -> float | None:
    """The share of the truly best next view's gain over a random one that policy ``name``'s next
    view captures after one move, over the starts where some reachable pose shows the difference:
    (chosen - random) / (best - random), each with the policy's own evidence and stop rule."""
    p = m.offline.policies.get(name)
    if not p or len(p.get("nbv_reachable", [])) < 2:
        return None
    chosen, rnd, best = (p[k + "_reachable"][1] for k in ("nbv", "random", "best_view"))
    return (chosen - rnd) / (best - rnd) if best > rnd else None


def _gap_ceiling(m: metrics.Active) -> float | None:
    """The most ``active.policy``'s next view can beat a random one by after one move, if it did as
    well as the random one where no pose truly shows the difference (there the answer is luck):
    the share of starts where some pose shows it, times what the random next view leaves wrong there."""
    reach, off = m.offline_reachable, m.offline
    if not reach or not off.starts or len(reach.get("random", [])) < 2:
        return None
    return reach["starts"] / off.starts * (1.0 - reach["random"][1])


def _at(d: dict | None, key: str):
    return (d or {}).get(key)


def _policy(name: str, what: str):
    return lambda m: getattr(m.policies[name], what) if name in m.policies else None


# stage -> (title, [(column, its figure as a function of the stage's typed metrics)])
TABLES = {
    "rank": (
        "Ranking: ambiguity of the label views against the difference masks",
        [
            ("spearman_gt", lambda m: m.group_mean.spearman_gt),
            ("ambiguity, non-discriminative views", lambda m: m.group_mean.mean_ambiguity_nondiscriminative),
            ("ambiguity, discriminative views", lambda m: m.group_mean.mean_ambiguity_discriminative),
            ("codebook median error (deg)", lambda m: m.group_mean.orientation_median_error_deg),
        ],
    ),
    "validate": (
        "Classifier on the recorded frames, by the ambiguity of the true view",
        [
            ("< 0.25", lambda m: m.accuracy.get("lt_0.25")),
            ("n", lambda m: m.n.get("lt_0.25")),
            ("< 0.5", lambda m: m.accuracy.get("lt_0.5")),
            ("n ", lambda m: m.n.get("lt_0.5")),
            ("< 0.75", lambda m: m.accuracy.get("lt_0.75")),
            ("all", lambda m: m.accuracy.get("all")),
            ("one class", lambda m: m.one_class_fraction),
            ("RGB-D detector: IoU >= 0.7", lambda m: _at(m.detector, "iou_ge_0.7")),
            ("median IoU", lambda m: _at(m.detector, "median_iou")),
            ("position error (m)", lambda m: _at(m.detector, "median_position_error_m")),
        ],
    ),
    "active": (
        "Active classification (online: simulated trials; offline: the recorded circles)",
        [
            ("policy", lambda m: m.policy),
            ("online", lambda m: m.online_accuracy),
            ("mean moves", lambda m: m.online_mean_moves),
            ("paper", _policy("paper", "online_accuracy")),
            ("belief", _policy("belief", "online_accuracy")),
            ("belief moves", _policy("belief", "mean_moves")),
            ("random next view", lambda m: m.online_random_accuracy),
            ("truly best next view", lambda m: m.online_best_accuracy),
            ("no move", lambda m: m.online_nomove_accuracy),
            ("fused", lambda m: m.online_fused_accuracy),
            ("position from depth", lambda m: m.online_detected_accuracy),
            ("ECE paper / belief", lambda m: [_policy(n, "ece")(m) for n in ("paper", "belief")]),
            ("trials", lambda m: m.n_trials),
            ("offline 0/1/2/3 moves", lambda m: m.offline_nbv_success),
            ("offline random", lambda m: m.offline_random_success),
            ("offline, truly best next view", lambda m: m.offline_best_view_success),
            (
                "1 move, where a view shows the difference: chosen / random / truly best",
                lambda m: [(m.offline_reachable.get(k) or [None, None])[1] for k in ("nbv", "random", "best_view")],
            ),
            ("starts there", lambda m: m.offline_reachable.get("starts")),
            (
                "share of the truly best view's gain over random: paper / belief",
                lambda m: [_oracle_share(m, n) for n in ("paper", "belief")],
            ),
            (
                "offline, 1 move, chosen minus random next view: paper / belief",
                lambda m: [_gap_at_one_move(m, n) for n in ("paper", "belief")],
            ),
            ("its ceiling", _gap_ceiling),
        ],
    ),
    "compare": (
        "The encoder's similarity against other metrics (Spearman with the ambiguity, mean over objects)",
        [
            ("encoder similarity", _object_mean("encoder")),
            ("pixel MSE", _object_mean("mse")),
            ("SIFT", _object_mean("sift")),
            ("CNN", _object_mean("cnn")),
        ],
    ),
}


# how a stage's columns are shown: one table per question (default: one table of every column)
SHOWN = {
    "active": [
        (
            "online: how often is the answer right, and at what cost?",
            [
                "policy",
                "online",
                "mean moves",
                "random next view",
                "truly best next view",
                "no move",
                "fused",
                "position from depth",
                "trials",
            ],
        ),
        ("online: each policy on the same trials", ["paper", "belief", "belief moves", "ECE paper / belief"]),
        (
            "offline: right after 0 / 1 / 2 / 3 moves on the recorded circles",
            ["offline 0/1/2/3 moves", "offline random", "offline, truly best next view"],
        ),
        (
            "offline: where some view shows the difference, does the next view find it?",
            [
                "1 move, where a view shows the difference: chosen / random / truly best",
                "starts there",
                "share of the truly best view's gain over random: paper / belief",
                "offline, 1 move, chosen minus random next view: paper / belief",
                "its ceiling",
            ],
        ),
    ]
}


# the renderer gap: each figure on the rasterised and on the path-traced recordings of one config
PATH_TRACED = "record.renderer=mitsuba"
GAP_FIGURES = [
    ("validate", "< 0.5"),
    ("validate", "all"),
    ("active", "online"),
    ("active", "paper"),
    ("active", "random next view"),
    ("active", "no move"),
    ("active", "position from depth"),
]
# the ranking by each encoder, without the same-pose start (meshes that need not share a frame)
NO_SAME_POSE = "rank.same_pose_start=false"
ENCODER_FIGURES = [
    "spearman_gt",
    "ambiguity, non-discriminative views",
    "ambiguity, discriminative views",
    "codebook median error (deg)",
]
BLOCKS = {
    name: (f"<!-- {name}: written by make results -->", f"<!-- /{name} -->") for name in ("renderer-gap", "encoders")
}
BLOCK = BLOCKS["renderer-gap"]
BLOCK_PAGES = {"renderer-gap": "recordings.md", "encoders": "encoder.md"}  # the docs page each block is in


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return " / ".join(_fmt(x) for x in v)
    if isinstance(v, float):  # cut, not rounded, to 3 decimals: 0.9499 reads 0.949, never as a 0.95 it is not
        return f"{math.floor(v * 1000 + 1e-9) / 1000:.3f}" if math.isfinite(v) else str(v)
    return str(v)


def collect(cfg: DictConfig, groups: list[str], preset: str, overrides: list[str]) -> list[dict]:
    """One row per group and stage of :data:`TABLES` whose artifact under this config is complete."""
    from aoc.app import compose

    rows = []
    for group in groups:
        c = compose(group, preset, [*overrides, f"artifacts_dir={cfg.artifacts_dir}"])
        for stage, (folder, done) in locate(c, "all").items():
            if stage not in TABLES or not done:
                continue
            manifest = store.read_manifest(folder)
            typed = metrics.read(stage, folder)
            rows.append(
                {
                    "group": group,
                    "stage": stage,
                    "preset": preset,
                    "overrides": sorted(overrides),
                    "encoder": c.encoder.kind,
                    "key": folder.name,
                    "source": manifest.get("source"),
                    "created": manifest.get("created"),
                    "wall_s": manifest.get("wall_s"),
                    "values": {col: get(typed) for col, get in TABLES[stage][1]},
                }
            )
    return rows


def merge(old: list[dict], new: list[dict]) -> list[dict]:
    """``old`` with the rows of ``new`` replacing those of the same group, stage and config (the
    same overrides in any order are one config)."""
    ident = lambda r: (r["group"], r["stage"], r["preset"], tuple(sorted(r["overrides"])))  # noqa: E731
    out = {ident(r): r for r in old}
    out.update({ident(r): r for r in new})
    return sorted(out.values(), key=lambda r: (list(TABLES).index(r["stage"]), r["group"], r["preset"], r["overrides"]))


def renderer_gap(rows: list[dict]) -> str:
    """The table of :data:`GAP_FIGURES` for every config measured on both recordings: the
    rasterised figure, the path-traced one (the same config plus ``record.renderer=mitsuba``) and
    path-traced minus rasterised ("" when no config has both)."""
    by = {(r["group"], r["stage"], r["preset"], tuple(r["overrides"])): r for r in rows}
    lines = []
    for (group, stage, preset, over), traced in sorted(by.items()):
        base = by.get((group, stage, preset, tuple(o for o in over if o != PATH_TRACED)))
        if PATH_TRACED not in over or base is None:
            continue
        rest = " ".join(f"`{o}`" for o in over if o != PATH_TRACED) or "(default)"
        for st, col in GAP_FIGURES:
            a, b = base["values"].get(col), traced["values"].get(col)
            if st != stage or not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
                continue
            src = " / ".join((x.get("source") or "-")[:7] for x in (base, traced))
            lines.append(
                f"| `{group}` | {preset} | {rest} | {stage}: {col} | {_fmt(a)} | {_fmt(b)} | {b - a:+.3f} | {src} |"
            )
    if not lines:
        return ""
    return "\n".join(
        [
            "| group | preset | overrides | figure | rasterised | path-traced | difference | sources |",
            "|---|---|---|---|---|---|---|---|",
            *lines,
        ]
    )


def encoder_table(rows: list[dict]) -> str:
    """Per group, the rank figures (:data:`ENCODER_FIGURES`) of every encoder measured without the
    same-pose start and with no other override than the encoder ("" when there is none)."""
    lines = []
    for r in rows:
        rest = [o for o in r["overrides"] if o != NO_SAME_POSE and not o.startswith("encoder=")]
        if r["stage"] != "rank" or NO_SAME_POSE not in r["overrides"] or rest:
            continue
        vals = " | ".join(_fmt(r["values"].get(c)) for c in ENCODER_FIGURES)
        lines.append(f"| `{r['group']}` | {r['preset']} | {r['encoder']} | {vals} | {(r.get('source') or '-')[:7]} |")
    if not lines:
        return ""
    head = "| group | preset | encoder | " + " | ".join(ENCODER_FIGURES) + " | source |"
    return "\n".join([head, "|" + "---|" * (len(ENCODER_FIGURES) + 4), *sorted(lines)])  # by group, preset, encoder


def with_block(text: str, table: str, name: str = "renderer-gap") -> str:
    """``text`` with what stands between the markers of block ``name`` (:data:`BLOCKS`)
    replaced by ``table``."""
    start, end = BLOCKS[name]
    if start not in text or end not in text:
        return text
    head, rest = text.split(start, 1)
    return head + start + "\n" + table + "\n" + end + rest.split(end, 1)[1]


def markdown(rows: list[dict]) -> str:
    lines = [
        "# Measured results",
        "",
        "Written by `make results` from the artifacts' metrics files (never by hand). Each row: the",
        "config it was measured with (remake it with `make all GROUP=<group> PRESET=<preset> ARGS='<overrides>'`",
        "then `make results GROUPS=<group> PRESET=<preset> ARGS='<overrides>'`), the encoder, the source",
        "revision the artifact was computed from and when.",
        "",
    ]
    for stage, (title, cols) in TABLES.items():
        mine = [r for r in rows if r["stage"] == stage]
        if mine:
            for heading, shown in SHOWN.get(stage, [(title, [c for c, _ in cols])]):
                lines += [f"## {stage}: {heading}", "", *_table(mine, shown), ""]
    gap = renderer_gap(rows)
    if gap:
        lines += ["## renderer gap: path-traced against rasterised recordings, the same config", "", gap, ""]
    enc = encoder_table(rows)
    if enc:
        lines += [f"## encoders: the ranking by each encoder, `{NO_SAME_POSE}`", "", enc, ""]
    return "\n".join(lines)


def _table(mine: list[dict], cols: list[str]) -> list[str]:
    """The lines of one markdown table: a row per artifact, the columns ``cols`` of its values."""
    lines = [
        "| group | preset | overrides | encoder | " + " | ".join(cols) + " | source | created |",
        "|" + "---|" * (len(cols) + 6),
    ]
    configs = {}  # one line per artifact: configs that differ only where this stage does not look share it
    for r in mine:
        configs.setdefault((r["group"], r["key"]), []).append(" ".join(f"`{o}`" for o in r["overrides"]) or "(default)")
    for r in mine:
        over = " / ".join(configs.pop((r["group"], r["key"]), []))
        if not over:
            continue
        vals = " | ".join(_fmt(r["values"].get(c)) for c in cols)
        lines.append(
            f"| `{r['group']}` | {r['preset']} | {over} | {r['encoder']} | {vals} | "
            f"{r['source'] or '-'} | {(r['created'] or '-')[:10]} |"
        )
    return lines


def write(rows: list[dict], docs: Path = DOCS) -> Path:
    """Merge ``rows`` into ``docs/results.json``, write ``docs/results.md``, and the renderer gap
    and the encoder table into their pages' blocks (:data:`BLOCK_PAGES`) where those pages exist."""
    docs.mkdir(parents=True, exist_ok=True)
    table = docs / "results.json"
    old = json.loads(table.read_text()) if table.is_file() else []
    merged = merge(old, rows)
    store.write_json(table, merged)
    out = docs / "results.md"
    out.write_text(markdown(merged) + "\n")
    blocks = {
        "renderer-gap": renderer_gap(merged) or "(no config measured on both recordings yet)",
        "encoders": encoder_table(merged) or "(no ranking without the same-pose start yet)",
    }
    for name, page in BLOCK_PAGES.items():
        path = docs / page
        if path.is_file():
            text = path.read_text()
            new = with_block(text, blocks[name], name)
            if new != text:
                path.write_text(new)
    return out


@cli
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    groups = list(cfg.groups) or sorted(p.stem for p in (ROOT / "conf" / "group").glob("*.yaml"))
    overrides = [a for a in hc.overrides.task if a.split("=", 1)[0].lstrip("+~") not in NOT_CONFIG]
    rows = collect(cfg, groups, hc.runtime.choices["preset"], overrides)
    docs = os.environ.get(DOCS_ENV)
    out = write(rows, Path(docs) if docs else DOCS)
    print(
        f"{len(rows)} rows measured ({', '.join(sorted({r['group'] + ':' + r['stage'] for r in rows})) or 'none'}); "
        f"wrote {out}"
    )


if __name__ == "__main__":
    main()
