"""``python -m aoc.picture ARTIFACTS [GROUP] [PRESET]`` (``make picture``): the README's picture.

Copies the ranked view pairs of the group's first object (the rank stage's ``pairs_<object>.png``
of the current config; nothing is run) to ``docs/images/<group>_pairs.png``.
"""

import shutil
import sys

from aoc.app import ROOT, artifact_paths


def main(artifacts: str, group: str = "foodboxes", preset: str = "cpu") -> None:
    folder, done = artifact_paths(group, preset, "rank", [f"artifacts_dir={artifacts}"])["rank"]
    pictures = sorted(folder.glob("pairs_*.png")) if done else []
    if not pictures:
        sys.exit(f"error: no rank artifact of {group} (preset {preset}) under {artifacts}; run `make rank` first")
    out = ROOT / "docs" / "images" / f"{group}_pairs.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(pictures[0], out)
    print(f"{pictures[0]} -> {out}")


if __name__ == "__main__":
    main(*sys.argv[1:4])
