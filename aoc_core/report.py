"""Pictures a person looks at: contact sheets of views."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw


def contact_sheet(rows: list[list[np.ndarray]], row_labels: list[str], captions: list[list[str]] | None = None,
                  pad: int = 4, label_w: int = 110, scale_to: int = 96) -> Image.Image:
    """A grid of RGB tiles ``(S, S, 3)``, one labelled row per list, captions below the tiles.

    Tiles smaller than ``scale_to`` pixels are enlarged (nearest neighbour) so they can be seen.
    """
    if rows[0][0].shape[0] < scale_to:
        f = -(-scale_to // rows[0][0].shape[0])
        rows = [[np.repeat(np.repeat(t, f, 0), f, 1) for t in r] for r in rows]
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


def ambiguity_curves(histories: dict[str, np.ndarray], normalize: str, path) -> None:
    """The paper's mustard figure: normalised ambiguity over views sorted by it, one curve per
    number of descent steps (0 = codebook match only). ``histories``: object -> ``(N, steps + 1)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aoc_core.ambiguity import normalize as norm

    fig, axes = plt.subplots(1, len(histories), figsize=(5 * len(histories), 3.6), squeeze=False)
    for ax, (name, hist) in zip(axes[0], histories.items()):
        steps = hist.shape[1] - 1
        shown = sorted({0, 1, steps // 2, steps})
        for s in shown:
            ax.plot(np.sort(hist[:, s])[::-1], label=f"{s} steps (raw)", lw=1.2)
        ax.plot(np.sort(norm(hist[:, -1], normalize))[::-1], "k--", lw=1.5, label=f"ambiguity ({normalize})")
        ax.set_title(name)
        ax.set_xlabel("label views, sorted")
        ax.set_ylabel("similarity / ambiguity")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
