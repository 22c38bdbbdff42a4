"""``python -m aoc.where ARTIFACTS GROUP [PRESET]``: print where the pictures and metrics of a
group's current config are (the artifacts its cache keys point to; nothing is run)."""

import sys

from aoc.app import artifact_paths

PICTURES = {
    "render": ["sheet.png"],
    "encoder": ["reconstructions.png"],
    "rank": ["pairs_*.png", "ambiguity.png", "metrics.json"],
    "record": ["frames.png"],
    "classifier": ["inputs.png"],
    "validate": ["crops.png", "confusion.png", "metrics.json"],
    "reachability": ["reach.png"],
    "active": ["moves.png", "offline.png", "trial.png", "metrics.json"],
}


def main(artifacts: str, group: str, preset: str = "cpu") -> None:
    paths = artifact_paths(group, preset, "all", [f"artifacts_dir={artifacts}"])
    print(f"results of group {group!r} (preset {preset}):")
    for stage, patterns in PICTURES.items():
        folder, done = paths.get(stage, (None, False))
        if not done:
            print(f"  {stage}: not run yet")
            continue
        for pattern in patterns:
            for p in sorted(folder.glob(pattern)):
                print(f"  {p}")
    print("threshold sweep: `make summary` prints its table and folder")


if __name__ == "__main__":
    main(*sys.argv[1:4])
