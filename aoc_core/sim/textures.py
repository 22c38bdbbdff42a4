"""Procedural package artwork: the textures of the example objects.

Each painter draws one object's texture as an ``(H, W, 3) uint8`` image from a seed and a
*variant* (a flavour). Everything but the variant's own region is drawn from the same seed, so
two variants of one painter differ only where the flavour shows: the difference mask of a group
is then simply where the textures differ (:func:`difference_masks`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

FLAVOURS: dict[str, dict] = {
    # word on the pack, main colour of the picture, second colour, shape of the picture
    "strawberry": {"word": "STRAWBERRY", "fg": (205, 30, 50), "fg2": (40, 150, 50), "shape": "berry"},
    "blueberry": {"word": "BLUEBERRY", "fg": (50, 60, 170), "fg2": (90, 110, 210), "shape": "dots"},
    "chocolate": {"word": "CHOCOLATE", "fg": (100, 55, 25), "fg2": (160, 110, 60), "shape": "squares"},
    "classic": {"word": "CLASSIC", "fg": (230, 170, 20), "fg2": (120, 80, 20), "shape": "dots"},
    "hot": {"word": "EXTRA HOT", "fg": (200, 40, 20), "fg2": (250, 140, 0), "shape": "flame"},
    "honey": {"word": "HONEY", "fg": (215, 150, 30), "fg2": (120, 70, 10), "shape": "squares"},
    "lemon": {"word": "LEMON", "fg": (240, 220, 40), "fg2": (80, 160, 40), "shape": "berry"},
}


def font(size: int) -> ImageFont.FreeTypeFont:
    """DejaVu Sans Bold, which ships inside matplotlib (no system fonts needed)."""
    import matplotlib

    path = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans-Bold.ttf"
    return ImageFont.truetype(str(path), size)


def flavour(variant: str) -> dict:
    if variant not in FLAVOURS:
        raise ValueError(f"unknown variant {variant!r}; known: {sorted(FLAVOURS)}")
    return FLAVOURS[variant]


def fit_text(draw: ImageDraw.ImageDraw, box: tuple, text: str, fill, max_size: int = 400) -> None:
    """Write ``text`` centred in ``box = (x0, y0, x1, y1)``, as large as fits."""
    x0, y0, x1, y1 = box
    size = max_size
    while size > 6:
        f = font(size)
        l, t, r, b = draw.textbbox((0, 0), text, font=f)
        if r - l <= (x1 - x0) and b - t <= (y1 - y0):
            break
        size = int(size * 0.9)
    draw.text(((x0 + x1 - (r - l)) / 2 - l, (y0 + y1 - (b - t)) / 2 - t), text, font=f, fill=fill)


def pseudo_text(draw, rng: np.random.Generator, box: tuple, line_h: int, fill) -> None:
    """Rows of word-like blocks: the look of small print without needing legible glyphs."""
    x0, y0, x1, y1 = box
    y = y0
    while y + line_h <= y1:
        x = x0
        while x < x1:
            w = int(rng.integers(line_h, 5 * line_h))
            draw.rectangle((x, y + line_h // 4, min(x + w, x1), y + line_h - line_h // 4), fill=fill)
            x += w + line_h // 2
        y += int(line_h * 1.6)


def barcode(draw, rng: np.random.Generator, box: tuple) -> None:
    x0, y0, x1, y1 = box
    draw.rectangle(box, fill=(255, 255, 255))
    x = x0 + 4
    while x < x1 - 6:
        w = int(rng.integers(1, 5))
        if rng.random() < 0.55:
            draw.rectangle((x, y0 + 4, x + w - 1, y1 - 4), fill=(0, 0, 0))
        x += w


def nutrition_panel(draw, rng: np.random.Generator, box: tuple) -> None:
    x0, y0, x1, y1 = box
    draw.rectangle(box, fill=(250, 250, 245), outline=(0, 0, 0), width=3)
    fit_text(draw, (x0 + 8, y0 + 6, x1 - 8, y0 + (y1 - y0) // 8), "NUTRITION FACTS", (0, 0, 0))
    y = y0 + (y1 - y0) // 7
    row = max(8, (y1 - y0) // 14)
    while y + row < y1 - 6:
        draw.line((x0 + 6, y, x1 - 6, y), fill=(0, 0, 0), width=2)
        pseudo_text(draw, rng, (x0 + 10, y + 3, (x0 + x1) // 2, y + row - 2), row // 2, (40, 40, 40))
        pseudo_text(draw, rng, (x1 - (x1 - x0) // 5, y + 3, x1 - 10, y + row - 2), row // 2, (40, 40, 40))
        y += row


def flavour_picture(draw, rng: np.random.Generator, box: tuple, variant: str) -> None:
    """A picture of the flavour: its own shapes and colours, inside ``box``."""
    f = flavour(variant)
    x0, y0, x1, y1 = box
    draw.rounded_rectangle(box, radius=(x1 - x0) // 10, fill=tint(variant))
    w, h = x1 - x0, y1 - y0
    for _ in range(14):
        cx, cy = x0 + rng.uniform(0.15, 0.85) * w, y0 + rng.uniform(0.15, 0.85) * h
        r = rng.uniform(0.07, 0.14) * min(w, h)
        if f["shape"] == "berry":
            draw.polygon([(cx - r, cy - r * 0.6), (cx + r, cy - r * 0.6), (cx, cy + r * 1.2)], fill=f["fg"])
            draw.ellipse((cx - r * 0.5, cy - r, cx + r * 0.5, cy - r * 0.4), fill=f["fg2"])
        elif f["shape"] == "dots":
            draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=f["fg"], outline=f["fg2"], width=4)
        elif f["shape"] == "squares":
            draw.rectangle((cx - r, cy - r, cx + r, cy + r), fill=f["fg"], outline=f["fg2"], width=5)
        else:  # flame
            draw.polygon([(cx - r, cy + r), (cx, cy - 1.6 * r), (cx + r, cy + r)], fill=f["fg"])
            draw.polygon([(cx - r / 2, cy + r), (cx, cy - 0.6 * r), (cx + r / 2, cy + r)], fill=f["fg2"])


def tint(variant: str) -> tuple[int, int, int]:
    """A light background colour of the flavour, so its whole panel differs between flavours."""
    fg = np.array(flavour(variant)["fg"], float)
    return tuple(int(v) for v in 0.3 * fg + 0.7 * 255)


def difference_masks(textures: list[np.ndarray], dilate_px: int = 1) -> list[np.ndarray]:
    """For each texture, the texels that differ from at least one other texture, ``(H, W) bool``.

    Dilated by ``dilate_px`` so texels blended with a differing neighbour by texture filtering count.
    """
    stack = np.stack([t.astype(np.int16) for t in textures])
    masks = []
    for k in range(len(textures)):
        others = np.delete(stack, k, axis=0)
        m = np.any(np.abs(others - stack[k]) > 0, axis=(0, 3))
        if dilate_px:
            from scipy.ndimage import binary_dilation

            m = binary_dilation(m, iterations=dilate_px)
        masks.append(m)
    return masks


def to_image(draw_fn, size: tuple[int, int], bg) -> np.ndarray:
    """Run ``draw_fn(draw)`` on a fresh ``size = (W, H)`` canvas and return ``(H, W, 3) uint8``."""
    img = Image.new("RGB", size, bg)
    draw_fn(ImageDraw.Draw(img))
    return np.asarray(img).copy()
