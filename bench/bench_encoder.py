"""Encoders side by side: how well each tells two objects apart at the same pose, and its cost.

For every group given: both objects rendered at 200 Fibonacci rotations (cpu-preset crops, with
their difference masks). Per encoder:
* gap: mean similarity of A's clean view to B at the same pose on views that show no difference,
  less the same on views that show it (diff_fraction > 0.2): how much the encoder sees the label;
* margin kept: on the views that show the difference, the share where an augmented view of A (a
  photo background, brightness, contrast, saturation, blur, noise) stays closer to A's template
  than to B's at the same pose;
* encode ms/view (a batch of 200) and ms for one crop, on this machine's threads;
* training time (the encoder stage's wall time) and codebook views/s (the codebook stage's), from
  the manifests of the group's artifacts where they exist.
The AAE is measured where its encoder artifact exists for the group (`make train_aae GROUP=...`).
Prints a table and writes it to bench.json; asserts nothing.
"""

import argparse
import time

import numpy as np
import torch

from aoc_core.data import store
from aoc_core.perception import aae, encoders
from aoc_core.runner.pipeline import run_pipeline
from aoc_core.sim import backgrounds, geometry, render
from bench.common import ROOT, config, record

AUGMENT = dict(
    shift=0.0,
    scale=[1.0, 1.0],
    brightness=0.3,
    contrast=0.4,
    saturation=0.3,
    hue=0.03,
    blur_sigma=1.2,
    noise_std=0.03,
    invert_p=0.0,
    erase_area=[0.05, 0.15],
    erase_count=0,
)


def views_of(group: str, preset: str, artifacts: str, n: int = 200):
    cfg = config(f"group={group}", f"preset={preset}", f"artifacts_dir={artifacts}", "progress=false")
    out = {
        o.stage: o
        for o in run_pipeline(cfg, ROOT / "pipeline.yaml", target="cleanup", progress=False, echo=lambda line: None)
    }
    clean = out["cleanup"].path
    names = [o["name"] for o in artifacts.objects(clean)][:2]
    s = render.settings_from(dict(cfg.render))
    R = geometry.look_at_rotation(geometry.fibonacci_directions(n))
    views = {}
    for name in names:
        dm = artifacts.diff_mask_file(clean, name)
        views[name] = render.render_range(artifacts.mesh_file(clean, name), dm if dm.is_file() else None, s, R)
    return names, views, s.size, built(group, preset, artifacts, "aae")["encoder"]


def built(group: str, preset: str, artifacts: str, encoder: str) -> dict:
    """The complete ``encoder`` and ``codebook`` artifact folders of one encoder for a group (None where absent)."""
    out = run_pipeline(
        config(f"group={group}", f"preset={preset}", f"artifacts_dir={artifacts}", f"encoder={encoder}"),
        ROOT / "pipeline.yaml",
        target="codebook",
        dry_run=True,
        echo=lambda line: None,
    )
    return {o.stage: (o.path if o.status == "skipped" else None) for o in out}


def costs(found: dict) -> dict:
    """Training time (the encoder stage's wall time) and codebook views/s, from the manifests."""
    out = {"train_s": None, "codebook_views_per_s": None}
    if found.get("encoder") is not None:
        out["train_s"] = round(store.read_manifest(found["encoder"])["wall_s"], 1)
    if found.get("codebook") is not None:
        book = found["codebook"]
        n = sum(store.open_zarr(p)["R"].shape[0] for p in book.glob("*/codebook.zarr"))
        out["codebook_views_per_s"] = round(n / store.read_manifest(book)["wall_s"], 1)
    return out


def measure(enc, a: dict, b: dict, size: int) -> dict:
    torch.manual_seed(0)
    aug = aae.Augment(backgrounds.background_bank("mixed", size, 0), AUGMENT)
    x = torch.from_numpy(a["rgb"]).permute(0, 3, 1, 2).float() / 255.0
    with torch.no_grad():
        shown = (aug(x, torch.from_numpy(a["mask"])) * 255).round().byte().permute(0, 2, 3, 1).numpy()
    shows = np.maximum(a["diff_fraction"], b["diff_fraction"]) > 0.2
    enc.encode(shown[:1])  # warm-up: the first call pays one-off set-up
    t0 = time.perf_counter()
    ta = enc.encode(a["rgb"], a["mask"])
    per_view = (time.perf_counter() - t0) / len(ta)
    tb = enc.encode(b["rgb"], b["mask"])
    same = np.sum(enc.encode(a["rgb"]) * tb, 1)
    q = enc.encode(shown)
    t1 = time.perf_counter()
    for i in range(5):
        enc.encode(shown[i : i + 1])
    one = (time.perf_counter() - t1) / 5
    return {
        "gap": float(same[~shows].mean() - same[shows].mean()) if shows.any() and (~shows).any() else float("nan"),
        "margin_kept": float(np.mean((np.sum(q * ta, 1) > np.sum(q * tb, 1))[shows])) if shows.any() else float("nan"),
        "views_showing_difference": int(shows.sum()),
        "encode_ms_per_view": round(per_view * 1000, 2),
        "encode_ms_one_crop": round(one * 1000, 2),
        "dim": int(ta.shape[1]),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--groups", default="mustard_ideal,bottles,foodboxes")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--artifacts", default=str(ROOT / "artifacts"))
    args = ap.parse_args()
    render.choose_gl_platform("auto")
    cfg = config(f"preset={args.preset}")
    rows = {}
    for group in args.groups.split(","):
        names, views, size, aae_dir = views_of(group, args.preset, args.artifacts)
        candidates = {
            "mobilenet": encoders.FeatureMapEncoder(
                encoders.resolve_mobilenet_weights(None), cfg.encoder.input_px, cfg.encoder.blocks, cfg.encoder.pool
            )
        }
        if aae_dir is not None:
            candidates["aae"] = encoders.load(aae_dir)
        for label, enc in candidates.items():
            rows[f"{group}/{label}"] = measure(enc, views[names[0]], views[names[1]], size) | costs(
                built(group, args.preset, args.artifacts, label)
            )
        if aae_dir is None:
            rows[f"{group}/aae"] = {
                "note": f"no trained AAE for {group} at preset {args.preset}: make train_aae GROUP={group}"
            }
    print(f"encoder benchmark, preset {args.preset}, 200 rotations per group, torch threads {torch.get_num_threads()}")
    print(
        f"{'group/encoder':<24}{'gap':>8}{'margin kept':>13}{'ms/view':>9}{'ms one':>8}{'dim':>7}{'train s':>9}"
        f"{'codebook views/s':>18}"
    )
    show = lambda v: "-" if v is None else f"{v:g}"  # noqa: E731  (no artifact of that stage yet)
    for k, r in rows.items():
        if "note" in r:
            print(f"{k:<24}  {r['note']}")
            continue
        print(
            f"{k:<24}{r['gap']:>8.4f}{r['margin_kept']:>13.3f}{r['encode_ms_per_view']:>9.2f}{r['encode_ms_one_crop']:>8.2f}{r['dim']:>7}"
            f"{show(r['train_s']):>9}{show(r['codebook_views_per_s']):>18}"
        )
    record({"encoders": rows})


if __name__ == "__main__":
    main()
