"""``python -m stages.where ARTIFACTS GROUP``: print where the newest pictures and metrics of a group are."""

import sys
from pathlib import Path

PICTURES = ("render/*/sheet.png", "train_aae/*/reconstructions.png", "rank/*/pairs_*.png", "rank/*/ambiguity.png",
            "rank/*/metrics.json")


def main(artifacts: str, group: str) -> None:
    root = Path(artifacts) / group
    print(f"results of group {group!r}:")
    for pattern in PICTURES:
        found = sorted((p for p in root.glob(pattern) if (p.parent / "manifest.json").is_file()), key=lambda p: p.stat().st_mtime)
        newest = [p for p in found if p.parent == found[-1].parent] if found else []
        for p in newest:
            print(f"  {p}")


if __name__ == "__main__":
    main(*sys.argv[1:3])
