"""Stage ``encoder``: the view encoder every later stage uses (:mod:`aoc_core.perception.encoders`).

``encoder=mobilenet`` (default): a frozen ImageNet MobileNetV2, no training; the weights file is
copied in (``mobilenet_v2_features.pt``) and keyed by its content.
``encoder=aae`` (the paper): one joint Augmented Autoencoder for all objects of the group.
Inputs are re-rendered here under ``aae.light_variants`` random lights per view (intensity and
direction vary at render time); the rest of the augmentation is re-drawn for every sample.
Writes ``aae.pt`` (weights, ``torch.load(..., weights_only=True)``), ``aae.ckpt`` (Lightning),
``logs/`` (CSV), ``reconstructions.png`` (input / output / target) and images/s in the manifest.
Both write ``encoder.json``, what :func:`aoc_core.perception.encoders.load` reads.
"""

import shutil

import numpy as np

from aoc_core.data import artifacts, report, store
from aoc_core.perception import encoders
from aoc_core.sim import backgrounds, render

# the AAE (torch, Lightning) is imported where the stage runs: the runner imports every stage to read
# its declarations, and a dry run or a cached stage should not pay ~10 s for them

NAME = "encoder"
VERSION = 1
PARAMS = ["encoder", "aae", "seed"]
OUTPUTS = ["objects.json", encoders.SPEC]  # what the runner checks before it publishes
OPTIONAL = [encoders.MOBILENET_FILE, "aae.pt", "aae.ckpt", "reconstructions.png", artifacts.MODEL, "logs"]  # by encoder


def trains(params: dict) -> bool:
    """Whether this stage trains in the runner's process (the AAE): the runner then ends its idle
    pool of workers first, whose memory the training wants."""
    return params["encoder"]["kind"] == "aae"


def key_material(params: dict) -> dict:
    """A pretrained encoder is keyed by its weights' content and its settings, never by the AAE's."""
    e = params["encoder"]
    if e["kind"] == "aae":
        return params
    weights = encoders.resolve_mobilenet_weights(e.get("weights"))
    return {"encoder": e | {"weights": store.file_digest(weights)}}


def load_views(render_dir):
    listing = artifacts.objects(render_dir)
    settings = render.settings_of(render_dir)
    stores = [artifacts.views(render_dir, o["name"]) for o in listing]
    return listing, settings, stores


def run(ctx) -> dict:
    e = ctx.cfg.encoder
    if e.kind == "aae":
        return train_aae(ctx)
    weights = encoders.resolve_mobilenet_weights(e.get("weights"))
    shutil.copyfile(weights, ctx.out / encoders.MOBILENET_FILE)
    spec = {"kind": "mobilenet", "input_px": int(e.input_px), "blocks": int(e.blocks), "pool": int(e.pool)}
    store.write_json(ctx.out / encoders.SPEC, spec)
    enc = encoders.load(ctx.out)  # fails here, with the file named, if the weights do not fit
    listing = artifacts.objects(ctx.inputs["render"])
    artifacts.write_objects(ctx.out, listing)
    return spec | {"dim": enc.dim, "weights": str(weights)}


def train_aae(ctx) -> dict:
    import torch

    from aoc_core.perception import aae, training

    render.choose_gl_platform(ctx.gl_platform)
    c = ctx.cfg.aae
    listing, settings, stores = load_views(ctx.inputs["render"])
    mesh_dir = ctx.inputs["cleanup"]
    inputs, masks, targets = [], [], []
    for k, (obj, g) in enumerate(zip(listing, stores)):
        R = g["R"][:]
        variants_rgb, variants_mask = [], []
        for v in range(c.light_variants):
            lights = render.random_lights(
                len(R),
                seed=ctx.cfg.seed * 1000 + k * 100 + v,
                intensity=tuple(c.light_intensity),
                max_tilt_deg=c.light_max_tilt_deg,
            )
            parts = list(
                render.render_views(
                    artifacts.mesh_file(mesh_dir, obj["name"]), None, settings, R, ctx.workers, 256, lights
                )
            )
            variants_rgb.append(np.concatenate([p["rgb"] for p in parts]))
            variants_mask.append(np.concatenate([p["mask"] for p in parts]))
        inputs.append(np.stack(variants_rgb, 1))
        masks.append(np.stack(variants_mask, 1))
        targets.append(g["rgb"][:])
    data = aae.ViewPairs(np.concatenate(inputs), np.concatenate(masks), np.concatenate(targets))
    bank = backgrounds.background_bank(c.backgrounds, settings.size, ctx.cfg.seed, c.get("background_folder"))
    torch.manual_seed(ctx.cfg.seed)
    module = training.AAEModule(
        settings.size,
        list(c.filters),
        c.latent,
        lr=c.lr,
        bootstrap_ratio=c.bootstrap_ratio,
        bootstrap_per_image=c.bootstrap_per_image,
        augment=dict(c.augment),
        backgrounds=bank,
    )
    trainer_kwargs = dict(ctx.trainer) if ctx.trainer else {}
    stats = training.train_aae(
        module,
        data,
        ctx.work,
        ctx.out,
        c.max_steps,
        c.batch_size,
        ctx.cfg.seed,
        c.checkpoint_every,
        trainer_kwargs,
        ctx.progress,
    )
    aae.save_weights(module, ctx.out / "aae.pt")
    reconstruction_sheet(module, data, ctx.out / "reconstructions.png", ctx.cfg.seed)
    artifacts.write_objects(ctx.out, listing)
    arch = {"size": settings.size, "filters": list(c.filters), "latent": c.latent}
    store.write_json(ctx.out / artifacts.MODEL, arch)
    store.write_json(ctx.out / encoders.SPEC, {"kind": "aae"} | arch)
    return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in stats.items()} | {"train_views": len(data)}


def reconstruction_sheet(module, data, path, seed: int, n: int = 10) -> None:
    import torch

    module.eval()
    idx = np.random.default_rng(seed).choice(len(data), size=min(n, len(data)), replace=False)
    torch.manual_seed(seed)
    batch = torch.utils.data.default_collate([data[int(i)] for i in idx])
    with torch.no_grad():
        x = module.make_input(batch)
        y = module(x)
    to_img = lambda t: (t.permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255).astype(np.uint8)
    rows = [list(to_img(x)), list(to_img(y)), list(to_img(batch["target"]))]
    report.contact_sheet(rows, ["input", "output", "target"], scale_to=96).save(path)
