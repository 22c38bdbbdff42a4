"""Background images for augmented AAE inputs: real photographs shipped with scikit-image,
procedural textures, or every image in a folder the user names. Nothing is downloaded."""

from __future__ import annotations

from pathlib import Path

import numpy as np

SKIMAGE_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "cat",
    "immunohistochemistry",
    "brick",
    "grass",
    "gravel",
    "camera",
    "coins",
    "moon",
    "page",
    "text",
    "hubble_deep_field",
)


def _rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = (255 * (img - img.min()) / max(np.ptp(img), 1e-9)).astype(np.uint8)
    return img[..., :3]


def skimage_photos() -> list[np.ndarray]:
    """The photographs in ``SKIMAGE_PHOTOS`` that this scikit-image has on disk."""
    import skimage.data as data

    out = []
    for name in SKIMAGE_PHOTOS:
        try:
            out.append(_rgb(getattr(data, name)()))
        except Exception:  # a release may fetch some images on demand: skip those, never download
            continue
    return out


def procedural(n: int, size: int, seed: int) -> list[np.ndarray]:
    """Smooth random colour fields with stripes and blobs, ``n`` images of ``(size, size, 3)``."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        field = rng.random((size, size, 3))
        field = gaussian_filter(field, sigma=(rng.uniform(1, size / 8),) * 2 + (0,))
        yy, xx = np.mgrid[:size, :size] / size
        stripes = np.sin(2 * np.pi * rng.uniform(1, 8) * (xx * np.cos(rng.uniform(0, np.pi)) + yy)) * 0.15
        img = (field - field.min()) / max(np.ptp(field), 1e-9) + stripes[..., None]
        out.append((255 * np.clip(img, 0, 1)).astype(np.uint8))
    return out


def from_folder(folder: Path) -> list[np.ndarray]:
    from PIL import Image

    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
    if not files:
        raise FileNotFoundError(f"{folder}: no .png/.jpg/.bmp background images")
    return [np.asarray(Image.open(p).convert("RGB")) for p in files]


def background_bank(kind: str, size: int, seed: int, folder: str | None = None, n_crops: int = 512) -> np.ndarray:
    """``(n_crops, size, size, 3) uint8`` random crops of the chosen sources.

    ``kind``: ``skimage``, ``procedural``, ``mixed`` (both) or ``folder`` (the images in ``folder``).
    """
    from PIL import Image

    if kind == "folder":
        if not folder:
            raise ValueError("aae.backgrounds=folder needs aae.background_folder")
        sources = from_folder(Path(folder))
    else:
        sources = []
        if kind in ("skimage", "mixed"):
            sources += skimage_photos()
        if kind in ("procedural", "mixed") or not sources:
            sources += procedural(16, 4 * size, seed)
    rng = np.random.default_rng(seed)
    crops = []
    for i in range(n_crops):
        img = sources[i % len(sources)]
        h, w = img.shape[:2]
        side = int(rng.uniform(0.2, 1.0) * min(h, w))
        y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
        crops.append(np.asarray(Image.fromarray(img[y : y + side, x : x + side]).resize((size, size), Image.BILINEAR)))
    return np.stack(crops)
