"""The classifier's training with Lightning: its LightningModule (augmented inputs, single views
or twin sets), a class-balanced fit (:func:`aoc_core.perception.training.fit`) and the one recipe
that builds it from the ``classifier`` config."""

from __future__ import annotations

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F

from aoc_core.data import store
from aoc_core.perception.aae import Augment
from aoc_core.perception.classifier import TwinViews, build, to_input
from aoc_core.perception.training import CountsImages, fit, prepare_fit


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
        cuda = torch.cuda.get_rng_state(rgb.device) if rgb.is_cuda else None
        for k in range(rgb.shape[1]):  # torch's generators replayed: every object gets the same draw
            torch.set_rng_state(state)
            if cuda is not None:
                torch.cuda.set_rng_state(cuda, rgb.device)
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
