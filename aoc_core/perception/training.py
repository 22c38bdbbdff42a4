"""Training with Lightning: one fit for every network (seeded, quiet, checkpointed every
``checkpoint_every`` steps into ``work_dir`` and resumed from its ``checkpoints/last.ckpt`` after a
kill, CSV logs under ``out_dir/logs``), and the AAE's LightningModule. The classifier's is in
:mod:`aoc_core.perception.classifier_training`, so that the classifier's code is not part of the
encoder stage's cache key.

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

from aoc_core.data import store
from aoc_core.perception.aae import Augment, Decoder, Encoder, bootstrapped_l2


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


class _FitThreads(pl.Callback):
    """Torch's threads follow the cores that other processes leave free (see
    :mod:`aoc_core.runner.threads`); ``steps_at`` counts the steps run on each number of threads."""

    def __init__(self):
        self.governor = None

    def on_train_start(self, trainer, *args):
        from aoc_core.runner.threads import ThreadGovernor

        self.governor = ThreadGovernor()

    def on_train_batch_start(self, trainer, *args):
        self.governor.tick()

    def on_train_end(self, trainer, *args):
        self.governor.restore()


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
    ``steps``, ``final_loss``, and ``steps_at_threads`` (how many steps ran on each number of torch
    threads: fewer while other processes held cores)."""
    from pytorch_lightning.callbacks import ModelCheckpoint
    from pytorch_lightning.loggers import CSVLogger

    last = Path(work_dir) / "checkpoints" / "last.ckpt"
    set_aside_if_unreadable(last)
    first, threads = _FirstStep(), _FitThreads()
    kwargs = {"max_epochs": -1, "log_every_n_steps": max(1, min(50, max_steps // 20)), **(trainer_kwargs or {})}
    trainer = pl.Trainer(
        max_steps=max_steps,
        logger=CSVLogger(str(out_dir), name="logs", version=0),
        enable_progress_bar=progress,
        enable_model_summary=False,
        callbacks=[
            ModelCheckpoint(dirpath=str(last.parent), every_n_train_steps=checkpoint_every, save_last=True),
            first,
            threads,
        ],
        **kwargs,
    )
    trainer.fit(module, loader, ckpt_path=str(last) if last.is_file() else None)
    return trainer, {
        "images_per_s": module.images_per_second(),
        "resumed_from_step": first.step or 0,
        "steps": trainer.global_step,
        "final_loss": float(trainer.callback_metrics.get("train/loss", float("nan"))),
        "steps_at_threads": {
            str(k): v for k, v in sorted((threads.governor.steps_at if threads.governor else {}).items())
        },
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
