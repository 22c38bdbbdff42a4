"""The Augmented Autoencoder (Sundermeyer et al., ECCV 2018), trained jointly on a group's objects.

Input: a view rendered under random light, pasted on a random background and augmented (colour,
blur, noise, occlusions, small shift and scale), re-drawn for every sample of every batch.
Target: the clean view of the same orientation. Loss: bootstrapped L2, the mean of the largest
1/ratio squared pixel errors of each image (the original AAE per image; the reference code of the
paper took them over the whole batch, available as ``bootstrap_per_image=False``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class Encoder(nn.Module):
    def __init__(self, size: int, filters: tuple[int, ...], latent: int, kernel: int = 5):
        super().__init__()
        layers, c = [], 3
        for f in filters:
            layers += [nn.Conv2d(c, f, kernel, stride=2, padding=kernel // 2), nn.ReLU(inplace=True)]
            c = f
        self.conv = nn.Sequential(*layers)
        self.side = size // 2 ** len(filters)
        self.fc = nn.Linear(c * self.side * self.side, latent)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.conv(x).flatten(1))


class Decoder(nn.Module):
    def __init__(self, size: int, filters: tuple[int, ...], latent: int, kernel: int = 5):
        super().__init__()
        self.side, self.c0 = size // 2 ** len(filters), filters[-1]
        self.fc = nn.Linear(latent, self.c0 * self.side * self.side)
        layers, c = [], self.c0
        outs = list(reversed(filters[:-1])) + [3]
        for i, f in enumerate(outs):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c, f, kernel, padding=kernel // 2)]
            layers += [nn.ReLU(inplace=True)] if i < len(outs) - 1 else [nn.Sigmoid()]
            c = f
        self.deconv = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconv(F.relu(self.fc(z)).view(-1, self.c0, self.side, self.side))


def bootstrapped_l2(output: torch.Tensor, target: torch.Tensor, ratio: int = 4, per_image: bool = True) -> torch.Tensor:
    """Mean of the top ``1/ratio`` squared errors, per image (default) or over the whole batch."""
    err = ((output - target) ** 2).sum(1).flatten(1)  # (B, H*W): per-pixel error over channels
    if not per_image:
        err = err.flatten()[None]
    k = max(1, err.shape[1] // ratio)
    return err.topk(k, dim=1).values.mean()


class Augment(nn.Module):
    """Batch augmentation of the rendered input: background, affine, colour, blur, noise, erasing."""

    def __init__(self, backgrounds: np.ndarray, p: dict):
        super().__init__()
        import kornia.augmentation as K

        self.register_buffer("bg", torch.from_numpy(backgrounds).permute(0, 3, 1, 2).float() / 255.0, persistent=False)
        self.geometric = K.RandomAffine(
            degrees=0.0, translate=(p["shift"], p["shift"]), scale=tuple(p["scale"]), p=1.0, padding_mode="border"
        )
        self.photometric = K.AugmentationSequential(
            K.ColorJitter(
                brightness=p["brightness"], contrast=p["contrast"], saturation=p["saturation"], hue=p["hue"], p=0.8
            ),
            K.RandomGaussianBlur((5, 5), (0.1, p["blur_sigma"]), p=0.5),
            K.RandomGaussianNoise(std=p["noise_std"], p=0.5),
            K.RandomInvert(p=p["invert_p"]),
        )
        self.erasing = nn.ModuleList(
            K.RandomErasing(scale=tuple(p["erase_area"]), ratio=(0.3, 3.3), p=0.5, value=0.0)
            for _ in range(p["erase_count"])
        )

    def forward(self, rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        idx = torch.randint(len(self.bg), (rgb.shape[0],), device=rgb.device)
        x = torch.where(mask[:, None], rgb, self.bg[idx])
        x = self.photometric(self.geometric(x)).clamp(0, 1)
        for erase in self.erasing:  # occlusions: random grey-level blocks
            x = erase(x)
        return x


@torch.no_grad()
def encode(encoder: Encoder, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """L2-normalised embeddings ``(N, D) float32`` of ``(N, S, S, 3) uint8`` images."""
    encoder.eval()
    out = []
    for s in range(0, len(images), batch):
        x = torch.from_numpy(np.ascontiguousarray(images[s : s + batch])).permute(0, 3, 1, 2).float() / 255.0
        out.append(F.normalize(encoder(x), dim=1).numpy())
    return np.concatenate(out) if out else np.zeros((0, encoder.fc.out_features), np.float32)


def load_encoder(weights_path, size: int, filters, latent: int) -> Encoder:
    """The encoder from a weights file written by the encoder stage (``encoder=aae``) (``weights_only`` safe)."""
    state = torch.load(weights_path, map_location="cpu", weights_only=True)
    enc = Encoder(size, tuple(filters), latent)
    enc.load_state_dict({k[len("encoder.") :]: v for k, v in state.items() if k.startswith("encoder.")})
    return enc.eval()


class ViewPairs(torch.utils.data.Dataset):
    """(input variant, target) pairs from in-memory arrays; the light variant is drawn per sample."""

    def __init__(self, inputs: np.ndarray, masks: np.ndarray, targets: np.ndarray):
        # inputs (N, V, S, S, 3) uint8 rendered under V random lights, masks (N, V, S, S), targets (N, S, S, 3)
        self.inputs, self.masks, self.targets = inputs, masks, targets

    def __len__(self) -> int:
        return len(self.targets)

    def __getitem__(self, i: int) -> dict:
        v = int(torch.randint(self.inputs.shape[1], ()))
        return {
            "input_rgb": torch.from_numpy(self.inputs[i, v]).permute(2, 0, 1).float() / 255.0,
            "input_mask": torch.from_numpy(self.masks[i, v]),
            "target": torch.from_numpy(self.targets[i]).permute(2, 0, 1).float() / 255.0,
        }


def save_weights(module: nn.Module, path) -> None:
    """Encoder and decoder weights of a trained ``training.AAEModule``, as a plain state dict
    (loads with ``weights_only=True``)."""
    state = {k: v.detach().cpu() for k, v in module.state_dict().items() if k.startswith(("encoder.", "decoder."))}
    torch.save(state, path)
