"""Training with Lightning: the LightningModules of the AAE and of the classifier, and one fit for
both (seeded, quiet, checkpointed every ``checkpoint_every`` steps into ``work_dir`` and resumed
from its ``checkpoints/last.ckpt`` after a kill, CSV logs under ``out_dir/logs``).

Only training imports this module. The networks and their inference live in
:mod:`aoc_core.perception.aae` and :mod:`aoc_core.perception.classifier`, which do not import
Lightning: it takes seconds to import, and a robot's classifier (``make serve``, a robot
program) needs the networks only."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from aoc_core.data import store
from aoc_core.perception.aae import Augment, Decoder, Encoder, bootstrapped_l2
from aoc_core.perception.classifier import build, to_input


class CountsImages:
    """Mixin for a LightningModule: training images/s since fitting started (``_images`` is
    incremented by ``training_step``)."""

    _images, _t0 = 0, None

    def on_train_start(self):
        self._t0, self._images = time.perf_counter(), 0

    def images_per_second(self) -> float:
        return self._images / max(time.perf_counter() - self._t0, 1e-9) if self._t0 else 0.0


def prepare_fit(seed: int) -> None:
    """Quiet Lightning's banners and known warnings, and seed everything, before a fit."""
    import logging
    import warnings

    for name in ("pytorch_lightning", "lightning.pytorch", "lightning_fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)  # no "GPU available" banners
    warnings.filterwarnings("ignore", message=".*(LeafSpec|log_every_n_steps|litlogger|weights_only|num_workers).*")
    pl.seed_everything(seed, workers=True, verbose=False)


class _FirstStep(pl.Callback):
    """Remembers the global step at which fitting started (non-zero after a resume)."""

    def __init__(self):
        self.step = None

    def on_train_batch_start(self, trainer, *args):
        if self.step is None:
            self.step = trainer.global_step


def fit(
    module: CountsImages,
    loader: torch.utils.data.DataLoader,
    work_dir,
    out_dir,
    max_steps: int,
    checkpoint_every: int,
    trainer_kwargs: dict | None = None,
    progress: bool = True,
) -> tuple[pl.Trainer, dict]:
    """Fit ``module`` for ``max_steps`` batches of ``loader`` (call :func:`prepare_fit` before
    building the loader); returns the trainer and ``images_per_s``, ``resumed_from_step``,
    ``steps``, ``final_loss``."""
    from pytorch_lightning.callbacks import ModelCheckpoint
    from pytorch_lightning.loggers import CSVLogger

    last = Path(work_dir) / "checkpoints" / "last.ckpt"
    set_aside_if_unreadable(last)
    first = _FirstStep()
    kwargs = {"max_epochs": -1, "log_every_n_steps": max(1, min(50, max_steps // 20)), **(trainer_kwargs or {})}
    trainer = pl.Trainer(
        max_steps=max_steps,
        logger=CSVLogger(str(out_dir), name="logs", version=0),
        enable_progress_bar=progress,
        enable_model_summary=False,
        callbacks=[
            ModelCheckpoint(dirpath=str(last.parent), every_n_train_steps=checkpoint_every, save_last=True),
            first,
        ],
        **kwargs,
    )
    trainer.fit(module, loader, ckpt_path=str(last) if last.is_file() else None)
    return trainer, {
        "images_per_s": module.images_per_second(),
        "resumed_from_step": first.step or 0,
        "steps": trainer.global_step,
        "final_loss": float(trainer.callback_metrics.get("train/loss", float("nan"))),
    }


def set_aside_if_unreadable(ckpt: Path) -> Path | None:
    """Move a checkpoint that does not load (a 0-byte file from a full disk, a cut copy, a planted
    pickle, which loading weights only refuses) to ``<name>.unreadable-<time>`` and say so, so that
    training starts over instead of failing on it at every run; return where it went."""
    import sys

    if not ckpt.is_file():
        return None
    try:
        torch.load(ckpt, map_location="cpu", weights_only=True)
        return None
    except Exception as e:  # noqa: BLE001 - whatever makes it unreadable, the answer is the same
        why = f"{type(e).__name__}: {e}".strip().rstrip(":")
    aside = ckpt.with_name(f"{ckpt.name}.unreadable-{time.strftime('%Y%m%d-%H%M%S')}")
    ckpt.replace(aside)
    print(
        f"warning: checkpoint {ckpt} does not load ({why[:200]}); set aside as {aside.name}, training starts over",
        file=sys.stderr,
    )
    return aside


class AAEModule(CountsImages, pl.LightningModule):
    """Encoder + decoder trained with the bootstrapped L2 loss on augmented inputs."""

    def __init__(
        self,
        size: int,
        filters: list[int],
        latent: int,
        lr: float = 2e-4,
        bootstrap_ratio: int = 4,
        bootstrap_per_image: bool = True,
        augment: dict | None = None,
        backgrounds: np.ndarray | None = None,
    ):
        super().__init__()
        augment = store.plain(augment)  # checkpoints hold plain data: they load with weights_only=True
        self.save_hyperparameters(ignore=["backgrounds"])
        self.encoder = Encoder(size, tuple(filters), latent)
        self.decoder = Decoder(size, tuple(filters), latent)
        bg = backgrounds if backgrounds is not None else np.full((1, size, size, 3), 127, np.uint8)
        self.augment = Augment(bg, augment) if augment else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))

    def make_input(self, batch) -> torch.Tensor:
        rgb, mask = batch["input_rgb"], batch["input_mask"]
        return self.augment(rgb, mask) if self.augment is not None else rgb

    def training_step(self, batch, batch_idx):
        with torch.no_grad():
            x = self.make_input(batch)
        loss = bootstrapped_l2(self(x), batch["target"], self.hparams.bootstrap_ratio, self.hparams.bootstrap_per_image)
        self.log("train/loss", loss, prog_bar=True)
        self._images += len(x)
        return loss

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)


class ClassifierModule(CountsImages, pl.LightningModule):
    def __init__(
        self,
        n_classes: int,
        lr: float = 1e-3,
        weight_decay: float = 1e-4,
        weights_path: str | None = None,
        augment: dict | None = None,
        backgrounds: np.ndarray | None = None,
        size: int = 64,
        arch: str = "resnet18",
        mobilenet: dict | None = None,
    ):
        super().__init__()
        augment, mobilenet = (
            store.plain(augment),
            store.plain(mobilenet or {}),
        )  # plain data: loads with weights_only=True
        self.save_hyperparameters(ignore=["backgrounds"])
        self.model = build(arch, n_classes, weights_path, **mobilenet)
        bg = backgrounds if backgrounds is not None else np.full((1, size, size, 3), 127, np.uint8)
        self.augment = Augment(bg, augment) if augment else None

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.model(to_input(rgb))

    def make_input(self, batch) -> torch.Tensor:
        """The augmented inputs of a batch: ``(B, 3, S, S)`` views, or ``(B, C, 3, S, S)`` twin sets
        (:class:`aoc_core.perception.classifier.TwinViews`), flattened object by object."""
        rgb, mask = batch["rgb"], batch["mask"]
        if rgb.ndim == 4:
            return self.augment(rgb, mask) if self.augment is not None else rgb
        if self.augment is None:
            return rgb.transpose(0, 1).flatten(0, 1)
        state, out = torch.get_rng_state(), []
        for k in range(rgb.shape[1]):  # torch's generator replayed: every object gets the same draw
            torch.set_rng_state(state)
            out.append(self.augment(rgb[:, k], mask[:, k]))
        return torch.cat(out)

    @staticmethod
    def labels_of(batch) -> torch.Tensor:
        """The labels in the order of :meth:`make_input`."""
        y = batch["label"]
        return y.transpose(0, 1).flatten() if y.ndim == 2 else y

    def training_step(self, batch, batch_idx):
        with torch.no_grad():
            x = self.make_input(batch)
        y = self.labels_of(batch)
        logits = self(x)
        loss = F.cross_entropy(logits, y)
        self.log("train/loss", loss, prog_bar=True)
        self.log("train/acc", (logits.argmax(1) == y).float().mean())
        self._images += len(x)
        return loss

    def configure_optimizers(self):
        opt = torch.optim.AdamW(
            [p for p in self.parameters() if p.requires_grad],
            lr=self.hparams.lr,
            weight_decay=self.hparams.weight_decay,
        )
        total = max(1, self.trainer.max_steps)
        return {
            "optimizer": opt,
            "lr_scheduler": {
                "scheduler": torch.optim.lr_scheduler.OneCycleLR(opt, self.hparams.lr, total_steps=total),
                "interval": "step",
            },
        }


def train_aae(
    module: AAEModule,
    data: torch.utils.data.Dataset,
    work_dir,
    out_dir,
    max_steps: int,
    batch_size: int,
    seed: int,
    checkpoint_every: int,
    trainer_kwargs: dict | None = None,
    progress: bool = True,
) -> dict:
    """Fit ``module`` for ``max_steps`` (:func:`fit`: resumes from ``work_dir``);
    the final checkpoint goes to ``out_dir/aae.ckpt``."""
    prepare_fit(seed)
    loader = torch.utils.data.DataLoader(
        data,
        batch_size=batch_size,
        shuffle=True,
        drop_last=len(data) > batch_size,
        generator=torch.Generator().manual_seed(seed),
    )
    trainer, stats = fit(
        module,
        loader,
        work_dir,
        out_dir,
        max_steps,
        checkpoint_every,
        {"deterministic": False, "max_epochs": None, **(trainer_kwargs or {})},
        progress,
    )
    trainer.save_checkpoint(str(Path(out_dir) / "aae.ckpt"))
    return stats


def train_classifier(
    module: ClassifierModule,
    data: torch.utils.data.Dataset,
    work_dir,
    out_dir,
    max_steps: int,
    batch_size: int,
    seed: int,
    checkpoint_every: int,
    trainer_kwargs: dict | None = None,
    progress: bool = True,
) -> dict:
    """Fit for ``max_steps`` batches of ``batch_size`` views drawn class-balanced (single views, or
    twin sets of one view per class); resumes from ``work_dir`` like the AAE."""
    from aoc_core.perception.classifier import TwinViews

    prepare_fit(seed)
    generator = torch.Generator().manual_seed(seed)
    if isinstance(data, TwinViews):  # balanced by construction
        batch_size = max(1, batch_size // len(data.labels))
        sampler = torch.utils.data.RandomSampler(data, True, max_steps * batch_size, generator)
    else:
        counts = np.bincount(data.labels, minlength=module.hparams.n_classes).astype(float)
        weights = torch.from_numpy(1.0 / counts[data.labels])
        sampler = torch.utils.data.WeightedRandomSampler(weights, max_steps * batch_size, True, generator)
    loader = torch.utils.data.DataLoader(data, batch_size=batch_size, sampler=sampler, drop_last=True)
    return fit(module, loader, work_dir, out_dir, max_steps, checkpoint_every, trainer_kwargs, progress)[1]


def classifier_from_config(c, n_classes: int, size: int, seed: int) -> ClassifierModule:
    """The classifier to train, from the ``classifier`` config: the one recipe of the classifier
    stage, the group classifier and the benchmark (backgrounds drawn, then torch seeded)."""
    from aoc_core.sim import backgrounds

    bank = backgrounds.background_bank(c.backgrounds, size, seed, c.get("background_folder"))
    torch.manual_seed(seed)
    return ClassifierModule(
        n_classes,
        lr=c.lr,
        weight_decay=c.weight_decay,
        weights_path=c.weights,
        augment=dict(c.augment),
        backgrounds=bank,
        size=size,
        arch=c.arch,
        mobilenet=dict(c.mobilenet),
    )
