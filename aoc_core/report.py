"""Pictures a person looks at: contact sheets of views."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw


def contact_sheet(rows: list[list[np.ndarray]], row_labels: list[str], captions: list[list[str]] | None = None,
                  pad: int = 4, label_w: int = 110) -> Image.Image:
    """A grid of equally sized RGB tiles ``(S, S, 3)``, one labelled row per list, captions below tiles."""
    S = rows[0][0].shape[0]
    cols = max(len(r) for r in rows)
    cap_h = 12 if captions else 0
    W = label_w + cols * (S + pad) + pad
    H = len(rows) * (S + cap_h + pad) + pad
    sheet = Image.new("RGB", (W, H), (40, 40, 40))
    draw = ImageDraw.Draw(sheet)
    for r, (tiles, label) in enumerate(zip(rows, row_labels)):
        y = pad + r * (S + cap_h + pad)
        draw.text((6, y + S // 2 - 6), label, fill=(255, 255, 255))
        for c, tile in enumerate(tiles):
            x = label_w + pad + c * (S + pad)
            sheet.paste(Image.fromarray(tile), (x, y))
            if captions:
                draw.text((x + 2, y + S), captions[r][c], fill=(200, 200, 200))
    return sheet
